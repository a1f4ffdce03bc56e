"""Exact resume: run state saved atomically, verified on load, and a run killed with
SIGKILL that resumes to the very weights of an uninterrupted run."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from gats_mm.train.optim import warmup_schedule
from gats_mm.train.state import load_latest, save_state

LM_RUN = """
import sys
from gats_mm.train.lm import train_lm
out, log, resume = sys.argv[1], sys.argv[2], sys.argv[3] == "1"
train_lm(out, steps=80, texts=300, batch_size=8, width=32, depth=1, heads=2, held_out=20,
         log_every=4, save_every=6, log=log, resume=resume, progress=False)
"""


# MKL's float32 results can differ from one process to the next unless its conditional
# numerical reproducibility is on: without it 2 of 12 uninterrupted runs of LM_RUN here ended
# with other weights than the rest (at 40 steps); with it 30 of 30 agreed (README.md, "Interrupted training").
REPRODUCIBLE = {**os.environ, "MKL_CBWR": "AVX2"}


def lm_run(tmp_path, name, resume=False):
    return subprocess.Popen(
        [sys.executable, "-c", LM_RUN, str(tmp_path / name), str(tmp_path / f"{name}.jsonl"), "1" if resume else "0"],
        env=REPRODUCIBLE,
    )


def test_a_run_killed_with_sigkill_resumes_to_the_same_weights(tmp_path):
    assert lm_run(tmp_path, "whole").wait() == 0
    killed = lm_run(tmp_path, "killed")
    states = tmp_path / "killed.jsonl.states"
    deadline = time.monotonic() + 300
    while not (states / "state-00000018").is_dir():  # killed mid-run, after at least three saves
        assert killed.poll() is None and time.monotonic() < deadline, "the run ended before it was killed"
        time.sleep(0.05)
    os.kill(killed.pid, signal.SIGKILL)
    killed.wait()
    assert lm_run(tmp_path, "killed", resume=True).wait() == 0
    whole, resumed = (load_file(tmp_path / name / "model.safetensors") for name in ("whole", "killed"))
    assert whole.keys() == resumed.keys() and all(torch.equal(whole[k], resumed[k]) for k in whole)
    logs = [
        [json.loads(line) for line in (tmp_path / f"{n}.jsonl").read_text().splitlines()] for n in ("whole", "killed")
    ]
    assert [r["step"] for r in logs[1]] == [r["step"] for r in logs[0]]
    assert [r["loss"] for r in logs[1]] == [r["loss"] for r in logs[0]]
    assert len(list(states.iterdir())) == 3  # the last three kept


def tiny_run(seed=0):
    torch.manual_seed(seed)
    model = torch.nn.Linear(3, 2)
    optimizer = torch.optim.Adam(model.parameters(), lr=0.1)
    return model, optimizer, warmup_schedule(optimizer, 2, 10), np.random.default_rng(seed)


def train_steps(model, optimizer, schedule, rng, n):
    for _ in range(n):
        x = torch.from_numpy(rng.standard_normal((4, 3)).astype(np.float32)) + torch.randn(4, 3)
        optimizer.zero_grad()
        model(x).pow(2).sum().backward()
        optimizer.step()
        schedule.step()


def test_state_round_trip_continues_exactly(tmp_path):
    a = tiny_run()
    train_steps(*a, 3)
    save_state(tmp_path, 3, *a, extra={"window": 1.5})
    train_steps(*a, 4)
    b = tiny_run(seed=1)  # other weights, other random streams: all replaced on load
    assert load_latest(tmp_path, *b) == (3, {"window": 1.5})
    train_steps(*b, 4)
    assert torch.equal(a[0].weight, b[0].weight) and torch.equal(a[0].bias, b[0].bias)
    assert a[2].get_last_lr() == b[2].get_last_lr()


@pytest.mark.parametrize("damage", ["truncate", "flip", "delete"])
def test_a_broken_state_is_named_and_the_one_before_is_used(tmp_path, capsys, damage):
    run = tiny_run()
    save_state(tmp_path, 1, *run)
    train_steps(*run, 1)
    newest = save_state(tmp_path, 2, *run) / "optimizer.safetensors"
    data = newest.read_bytes()
    if damage == "truncate":
        newest.write_bytes(data[: len(data) // 2])
    elif damage == "flip":
        newest.write_bytes(data[:-1] + bytes([data[-1] ^ 1]))
    else:
        newest.unlink()
    assert load_latest(tmp_path, *tiny_run())[0] == 1
    assert str(newest) in capsys.readouterr().err


def stopped_and_resumed_matches_whole(run, loop, monkeypatch, tmp_path) -> None:
    """``run(name, resume)`` trains 8 steps, saving every 4, logging to ``tmp_path / name.jsonl``
    through ``loop``'s ``optimizer_step``: a run stopped at step 6 and resumed goes on from its
    state of step 4 (steps 5-8 only) and ends with the uninterrupted run's weights and log."""
    run("whole")
    step = loop.optimizer_step

    def crash_at_6(loss, optimizer, schedule, at):
        if at == 6:
            raise KeyboardInterrupt
        return step(loss, optimizer, schedule, at)

    monkeypatch.setattr(loop, "optimizer_step", crash_at_6)
    with pytest.raises(KeyboardInterrupt):
        run("stopped")
    taken = []

    def counted(loss, optimizer, schedule, at):
        taken.append(at)
        return step(loss, optimizer, schedule, at)

    monkeypatch.setattr(loop, "optimizer_step", counted)
    run("stopped", resume=True)
    assert taken == [5, 6, 7, 8]  # it went on from the state of step 4, not from the start
    whole, resumed = (load_file(tmp_path / name / "model.safetensors") for name in ("whole", "stopped"))
    assert all(torch.equal(whole[k], resumed[k]) for k in whole)
    logs = [[json.loads(line)["loss"] for line in (tmp_path / f"{n}.jsonl").open()] for n in ("whole", "stopped")]
    assert len(logs[0]) == 8 and logs[0] == logs[1]


def test_an_interrupted_bimodal_run_resumes_to_the_same_weights(tmp_path, monkeypatch):
    """The text-image loop (``fit``, both passes)."""
    from test_bimodal import tiny_vit

    import gats_mm.train.text_image as text_image
    from gats_mm.train.bimodal import train_bimodal
    from gats_mm.world.dataset import build

    build(tmp_path / "train", 24, seed=0, workers=1, progress=False)
    build(tmp_path / "val", 8, seed=0, split="val", workers=1, progress=False)
    tiny_vit().save_pretrained(tmp_path / "vit")

    def run(name, resume=False):
        return train_bimodal(
            tmp_path / "train", tmp_path / "val", tmp_path / name, tmp_path / "vit",
            steps=8, batch_size=4, warmup=2, gats={"width": 16, "heads": 2}, val_images=8,
            log_every=2, save_every=4, log=tmp_path / f"{name}.jsonl", resume=resume, progress=False,
        )  # fmt: skip

    stopped_and_resumed_matches_whole(run, text_image, monkeypatch, tmp_path)


def test_an_interrupted_agent_run_resumes_to_the_same_weights(tmp_path, monkeypatch, demos):
    """The agent's loop (its numpy generator draws the windows and the dropped instructions)."""
    from test_bimodal import tiny_vit

    import gats_mm.agent.train as agent

    tiny_vit().save_pretrained(tmp_path / "vit")

    def run(name, resume=False):
        return agent.train_agent(
            demos, tmp_path / name, tmp_path / "vit", steps=8, batch_size=4, window=2, context=2, warmup=2,
            instruction_drop=0.5, actor={"width": 16, "depth": 1, "heads": 2}, gats={"width": 16, "heads": 2},
            find_weight=1, val_episodes=1, log_every=2, save_every=4, log=tmp_path / f"{name}.jsonl",
            resume=resume, progress=False,
        )  # fmt: skip

    stopped_and_resumed_matches_whole(run, agent, monkeypatch, tmp_path)


def test_a_save_removes_what_a_killed_save_left_half_written(tmp_path):
    half = tmp_path / ".state-00000002.x1y2z3"  # the temporary name write_atomically uses
    half.mkdir()
    (half / "model.safetensors").write_bytes(b"trunc")
    run = tiny_run()
    save_state(tmp_path, 1, *run)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["state-00000001"]
    assert load_latest(tmp_path, *tiny_run()) == (1, {})


def test_a_fresh_run_never_resumes_an_earlier_runs_states(tmp_path):
    from gats_mm.train.run import Run

    run = tiny_run()
    save_state(tmp_path / "log.jsonl.states", 99, *run)
    (tmp_path / "log.jsonl.states" / ".state-00000100.abc").mkdir()
    Run(10, *run, log=tmp_path / "log.jsonl", save=lambda: None, progress=False)
    assert not any((tmp_path / "log.jsonl.states").iterdir())
    assert Run(10, *tiny_run(), log=tmp_path / "log.jsonl", save=lambda: None, resume=True).done == 0


def test_a_log_line_cut_by_the_kill_is_dropped_on_resume(tmp_path):
    from gats_mm.train.run import Run

    run = tiny_run()
    save_state(tmp_path / "log.jsonl.states", 2, *run)
    lines = [json.dumps({"step": s, "loss": 1.0}) + "\n" for s in (1, 2, 3)]
    (tmp_path / "log.jsonl").write_text("".join(lines) + '{"step": 4, "lo')
    assert Run(10, *tiny_run(), log=tmp_path / "log.jsonl", save=lambda: None, resume=True, progress=False).done == 2
    assert (tmp_path / "log.jsonl").read_text() == "".join(lines[:2])


def test_resuming_to_another_length_says_the_schedule_changes(tmp_path, capsys):
    from gats_mm.train.run import Run

    run = Run(10, *tiny_run(), log=tmp_path / "log.jsonl", save=lambda: None, save_every=2, progress=False)
    for step in run:
        run.end_of(step, {"seen": step})
        if step == 4:
            break
    same = Run(10, *tiny_run(), log=tmp_path / "log.jsonl", save=lambda: None, resume=True, progress=False)
    assert (same.done, same.extra) == (4, {"seen": 4}) and "planned" not in capsys.readouterr().err
    Run(20, *tiny_run(), log=tmp_path / "log.jsonl", save=lambda: None, resume=True, progress=False)
    assert "planned for 10 steps and now runs to 20" in capsys.readouterr().err
