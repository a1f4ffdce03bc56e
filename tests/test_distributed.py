"""Data-parallel training: two CPU processes under torchrun (gloo), each on its
half of the global batch, end with the weights one process reaches on the whole batch.

lm, vit, bimodal (two passes through one GATS, both loss kinds) and the agent (with its finder's
losses) are compared. Their losses are means over counts that differ between the halves (real
token pairs, masked codes, valid steps, steps whose instruction is kept), so a rank's mean of its
own half would not do. Half the captions and instructions are dropped, so that in some steps one
rank's text projections get no gradient and the other's do. The two-process lm run is also
stopped before step 4 and resumed from its state of step 2. vq is left out: a code is an argmin
over the codebook, and a batch of 2 instead of 4 moves the convolutions' output by ~1e-7, enough
to move one of 1024 vectors to its second-nearest code, one dead-code restart more or less, and
the codebook apart.

torchrun runs this file as a script for the two-process run:
``python tests/test_distributed.py DATA OUT DEMOS FROZEN``.
"""

import functools
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

STEPS, BATCH = 5, 4


def train_stages(data: Path, out: Path, demos: Path, frozen: Path | None = None, interrupt: bool = False) -> None:
    """lm, vit, bimodal and the agent (on the demonstrations in ``demos``), 5 steps each on a
    global batch of 4, tiny sizes, learning rates high enough that the first steps move. The ViT
    freezes the LM of the run in ``frozen`` (this one's when None), and bimodal and the agent take
    that run's ViT, so that both runs train from the same models. ``interrupt``: the lm run stops
    before step 4 and resumes from its state of step 2."""
    import gats_mm.train.lm as lm
    from gats_mm.agent.train import train_agent
    from gats_mm.train import distributed
    from gats_mm.train.bimodal import train_bimodal
    from gats_mm.train.vit import train_vit

    frozen = frozen or out
    small = {"steps": STEPS, "batch_size": BATCH, "log_every": STEPS, "progress": False}
    train_lm = functools.partial(
        lm.train_lm, out / "lm", texts=200, width=32, depth=1, heads=2, held_out=8, lr=0.05, save_every=2,
        log=out / "lm.jsonl", **small,
    )  # fmt: skip
    if interrupt:
        step = lm.optimizer_step

        def stop_at_4(loss, optimizer, schedule, at):
            if at == 4:
                raise KeyboardInterrupt
            return step(loss, optimizer, schedule, at)

        lm.optimizer_step = stop_at_4
        with pytest.raises(KeyboardInterrupt):
            train_lm()
        lm.optimizer_step = step
        if distributed.is_main():
            shutil.copy(out / "lm.jsonl", out / "lm.stopped.jsonl")
    train_lm(resume=interrupt)
    # With half the captions dropped, vit steps 1-3 and bimodal steps 1 and 4 drop both of one rank's.
    text_image = {"val_images": 4, "warmup": 2, "caption_drop": 0.5, "gats": {"depth": 1, "width": 16, "heads": 2}}
    text_image |= small
    train_vit(
        data / "train", data / "val", out / "vit", frozen / "lm", vision={"width": 32, "depth": 2, "heads": 2},
        log=out / "vit.jsonl", **text_image,
    )  # fmt: skip
    train_bimodal(
        data / "train", data / "val", out / "bimodal", frozen / "vit", log=out / "bimodal.jsonl", **text_image
    )
    train_agent(
        demos, out / "agent", frozen / "vit", window=2, context=2, lr=0.01, warmup=2, instruction_drop=0.5,
        actor={"width": 16, "depth": 1, "heads": 2}, gats={"width": 16, "heads": 2}, find_weight=1, find_goal=True,
        val_episodes=1, log=out / "agent.jsonl", **small,
    )  # fmt: skip


@pytest.mark.skipif(
    not (torch.distributed.is_available() and torch.distributed.is_gloo_available()),
    reason="torch.distributed with the gloo backend is not available",
)
def test_two_processes_reach_the_weights_of_one_on_the_same_global_batch(tmp_path, demos):
    from gats_mm.world.dataset import build

    build(tmp_path / "data" / "train", 8, seed=0, workers=1, progress=False)
    build(tmp_path / "data" / "val", 4, seed=0, split="val", workers=1, progress=False)
    one, two = tmp_path / "one", tmp_path / "two"
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # one thread, as each rank has (two spin on two busy cores, 7x slower)
    try:
        train_stages(tmp_path / "data", one, demos)
    finally:
        torch.set_num_threads(threads)
    env = {k: v for k, v in os.environ.items() if k not in ("WORLD_SIZE", "RANK", "LOCAL_RANK")}
    env |= {"CUDA_VISIBLE_DEVICES": "", "OMP_NUM_THREADS": "1"}  # gloo on the CPU, one core per rank
    torchrun = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2"]
    args = [__file__, str(tmp_path / "data"), str(two), str(demos), str(one)]
    done = subprocess.run(torchrun + args, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    differences, logs = {}, {}
    for stage in ("lm", "vit", "bimodal", "agent"):
        a, b = (load_file(run / stage / "model.safetensors") for run in (one, two))
        assert a.keys() == b.keys()
        differences[stage] = max(float((a[k].double() - b[k].double()).abs().max()) for k in a)
        logs[stage] = [[json.loads(line) for line in (run / f"{stage}.jsonl").open()] for run in (one, two)]
    print("max abs weight difference, 2 processes vs 1:", differences)
    assert all(d < 1e-5 for d in differences.values()), differences
    for stage, (alone, ranks) in logs.items():
        assert [r["step"] for r in ranks] == list(range(1, STEPS + 1))  # rank 0 alone wrote it
        for r1, r2 in zip(alone, ranks, strict=True):  # the logged figures are the global batch's
            assert r1["loss"] == pytest.approx(r2["loss"], abs=1e-5), f"{stage} step {r1['step']}: logged loss"
            assert r1["grad_norm"] == pytest.approx(r2["grad_norm"], rel=1e-4)
    stopped = (two / "lm.stopped.jsonl").read_text().splitlines()
    assert len(stopped) == 3 and (two / "lm.jsonl").read_text().splitlines()[:2] == stopped[:2]  # resumed at 2


def test_each_rank_takes_its_rows_of_a_global_batch_the_world_size_divides(monkeypatch):
    from gats_mm.train import distributed

    monkeypatch.setattr(distributed, "world_size", lambda: 2)
    monkeypatch.setattr(distributed, "rank", lambda: 1)
    assert distributed.rows(8) == slice(4, 8)
    with pytest.raises(ValueError, match="global batch size 5 is not divisible by the 2 processes"):
        distributed.rows(5)


def test_one_process_is_left_as_it_was():
    from gats_mm.train import distributed

    assert not distributed.is_distributed() and distributed.world_size() == 1 and distributed.is_main()
    assert distributed.rows(5) == slice(0, 5)
    x = torch.ones(3)
    assert distributed.mean(x) is x and distributed.gather(x) is x and distributed.total(x) is x


if __name__ == "__main__":
    train_stages(*map(Path, sys.argv[1:5]), interrupt=True)
