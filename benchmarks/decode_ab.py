"""Streaming speed of this tree's ``gats_mm`` against another commit's, in one process.

This host's speed moves by tens of percent from one minute to the next, so two benchmark runs
minutes apart compare the host as much as the code. Here the other commit's package is exported
(``git archive``) and imported as ``gats_base`` beside ``gats_mm``; both build the same models
with the same random weights, and their calls are timed in alternation, so a slow minute slows
both alike. Two workloads, as ``caption_speed.py`` and ``agent_rate.py`` run them: 32 greedy
caption tokens after the image and "An image of" (the bimodal model's shapes, batch 1 and 8),
and the agent's rollout steps (the shipped agent's shapes, context 1, batch 1, λ = 0.5 and 0).
Both versions must produce the same tokens; the largest log-probability (caption) or logit
(agent) difference is printed.

    python benchmarks/decode_ab.py --base 669390f
"""

from __future__ import annotations

import argparse
import functools
import importlib
import statistics
import subprocess
import sys
import tarfile
import tempfile
import time
from io import BytesIO
from pathlib import Path

import torch

import gats_mm
from gats_mm.core.checkpoint import read_config
from gats_mm.inference.captioning import PROMPT, prompt_ids
from gats_mm.models.text import EOS_ID

ROOT = Path(__file__).resolve().parents[1]
# Where each module used here lives: in this layout's subpackages, or in the flat layout of the
# commits before them (a base may be either).
LAYOUTS = {
    "transformer": ("core.transformer", "transformer"),
    "vit": ("models.vit", "vit"),
    "bimodal": ("models.bimodal", "bimodal"),
    "train_agent": ("agent.train", "train.agent"),
}


def module(pkg, name: str):
    """Package ``pkg``'s module ``name`` (a key of :data:`LAYOUTS`), wherever its layout puts it."""
    for path in LAYOUTS[name]:
        try:
            return importlib.import_module(f"{pkg.__name__}.{path}")
        except ModuleNotFoundError as error:
            if not f"{pkg.__name__}.{path}".startswith(error.name or "?"):
                raise
    raise ModuleNotFoundError(f"{pkg.__name__} has no module {name} in any known layout")


def import_base(rev: str, where: Path):
    """The package ``gats_mm`` of commit ``rev``, imported as ``gats_base`` from ``where``."""
    archive = subprocess.run(["git", "archive", rev, "gats_mm"], cwd=ROOT, capture_output=True, check=True).stdout
    with tarfile.open(fileobj=BytesIO(archive)) as tar:
        tar.extractall(where, filter="data")
    package = where / "gats_base"
    (where / "gats_mm").rename(package)
    for source in package.rglob("*.py"):
        source.write_text(source.read_text().replace("gats_mm", "gats_base"))
    for shipped in ("checkpoints", "tokenizers"):  # its default paths resolve beside the package
        (where / shipped).symlink_to(ROOT / shipped)
    sys.path.insert(0, str(where))
    import gats_base

    return gats_base


def captioner(pkg):
    """caption_speed.py's model in package ``pkg``: random, [EOS] never decoded."""
    lm_config = {k: v for k, v in read_config(ROOT / "checkpoints" / "tiny" / "lm").items() if k != "kind"}
    shipped = read_config(ROOT / "checkpoints" / "tiny" / "bimodal")
    shape = {k: shipped["gats"][k] for k in ("depth", "width", "heads", "mlp_width")}
    transformer, vit, bimodal = (module(pkg, name) for name in ("transformer", "vit", "bimodal"))
    torch.manual_seed(0)
    lm, vision = transformer.Transformer(**lm_config), transformer.Transformer(**shipped["vision"])
    with torch.no_grad():
        lm.tokens.weight[EOS_ID] = 0
    return bimodal.swap(vit.ViT(lm, vision, vit.vit_gats(lm.width, vision.width)), **shape).eval()


def alternate(calls: dict, rounds: int) -> dict[str, float]:
    """Median seconds per call of each of ``calls``, timed in turns (the order flips each round)."""
    times = {name: [] for name in calls}
    for r in range(rounds):
        for name in list(calls)[:: 1 if r % 2 else -1]:
            start = time.perf_counter()
            calls[name]()
            times[name].append(time.perf_counter() - start)
    return {name: statistics.median(t) for name, t in times.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--base", required=True, help="the git revision to compare against")
    parser.add_argument("--rounds", type=int, default=12, help="caption rounds (agent: 20x as many steps)")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as where:
        base = import_base(args.base, Path(where))
        print(f"gats_mm of this tree against {args.base}, torch threads {torch.get_num_threads()}, in turns")
        print("| workload | base | this tree | this / base | largest difference |")
        print("| --- | ---: | ---: | ---: | ---: |")
        models = {"base": captioner(base), "this": captioner(gats_mm)}
        models["this"].load_state_dict(models["base"].state_dict())
        prompt = prompt_ids(PROMPT)
        for batch in (1, 8):
            image = torch.randint(512, (batch, 256))
            out = {k: m.caption(image, prompt, max_tokens=32) for k, m in models.items()}
            if [c.ids for c in out["base"]] != [c.ids for c in out["this"]]:
                raise SystemExit(f"batch {batch}: the two versions decode different captions")
            pairs = zip(out["base"], out["this"], strict=True)
            diff = max(abs(x - y) for a, b in pairs for x, y in zip(a.log_probs, b.log_probs, strict=True))
            calls = {k: functools.partial(m.caption, image, prompt, max_tokens=32) for k, m in models.items()}
            t = alternate(calls, args.rounds)
            ms = {k: 1000 * v / 32 for k, v in t.items()}
            print(f"| caption, batch {batch}, ms a token | {ms['base']:.2f} | {ms['this']:.2f} | "
                  f"{ms['this'] / ms['base']:.3f} | {diff:.1e} |")  # fmt: skip
        agents = {}
        for k, pkg in (("base", base), ("this", gats_mm)):
            torch.manual_seed(0)
            agents[k] = module(pkg, "train_agent").build_agent(context=1).eval()
        agents["this"].load_state_dict(agents["base"].state_dict())
        text, mask = agents["this"].tokenize(["push the red moon to the top left corner"])
        frame, effector = {"top": torch.randint(0, 512, (1, 256))}, torch.zeros(1, 2)
        for guidance in (0.5, 0.0):
            rollouts = {k: a.rollout(text, mask, guidance) for k, a in agents.items()}
            logits = [r.logits(frame, effector) for r in rollouts.values()]
            diff = (logits[0] - logits[1]).abs().max().item()
            t = alternate({k: functools.partial(r.act, frame, effector) for k, r in rollouts.items()}, 20 * args.rounds)
            rate = {k: 1 / v for k, v in t.items()}
            print(f"| agent step, λ = {guidance}, steps/s | {rate['base']:.1f} | {rate['this']:.1f} | "
                  f"{rate['this'] / rate['base']:.3f} | {diff:.1e} |")  # fmt: skip


if __name__ == "__main__":
    main()
