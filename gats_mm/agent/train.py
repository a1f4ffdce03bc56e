"""Recipe: train the GATS agent by behaviour cloning on expert demonstrations (``gats-mm train
agent``, section 4.2).

The language and vision models are frozen (the shipped LM, or MiniLM with ``language="minilm"``,
and the pretrained ViT's vision model); the action model, its input tokens, the action head and
the GATS are trained from scratch with cross-entropy on the expert's discretised actions. A
sample is a window of up to ``window`` consecutive environment steps of one successful
demonstration, ending at a uniformly drawn step (so early steps, which have less history, are
trained as often as any); shorter windows are padded. The instruction is dropped from GATS with
probability ``instruction_drop`` (the paper's p = 0.02) to train the unconditional policy of
classifier-free guidance.

With ``find_weight`` > 0 the loss adds that weight times the finder's cross-entropies
(:mod:`gats_mm.agent.find`): where the block the instruction names lies in the top camera's
frame (which patches, read from the frame's activations as the last GATS layer gathers them;
which position bins, read from the action stream), with ``find_goal`` the position bins of
where it is to go, and with ``find_reference`` the same two for the instruction's second block
(on the steps whose instruction names one), on every valid step whose instruction was not
dropped (the demonstrations must hold the ``named``, ``goal`` and ``reference`` positions these
need).

With ``privileged`` parts (:mod:`gats_mm.agent.privileged`, a diagnostic) the action model is
told them at every step, from the demonstrations' recorded positions and episode families; a
``privileged_drop`` share of the windows is told zeros instead, and with ``perception_split``
those windows train only the finder and the told ones only the policy.

Several folders train together (``demos`` a list, ``--demos A B``: the expert's demonstrations
and the agent's relabelled states of :mod:`gats_mm.agent.dagger`, or the views of
:mod:`gats_mm.agent.views`, whose episodes are used whether the agent succeeded or not); they
must hold the same cameras. Each folder can have its own ``privileged_drop``.

Validation: the last ``val_episodes`` successful demonstrations of the first folder are held
out (never trained on); every ``log_every`` steps their loss and the fraction of steps whose two
action bins are both predicted exactly are logged. Every random draw comes from one seeded numpy
generator, so a run resumes exactly (:class:`gats_mm.train.run.Run`). Under torchrun every rank
draws the same global batch and trains on its rows (:mod:`gats_mm.train.distributed`).
"""

from __future__ import annotations

import functools
import itertools
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
from tqdm import tqdm

from gats_mm.agent import privileged as told
from gats_mm.agent.actions import BINS, MAX_DELTA
from gats_mm.agent.demos import POSITIONS, Demos
from gats_mm.agent.find import Finder, Found, find_hits, find_loss, locate_loss
from gats_mm.agent.policy import Agent, action_model, agent_gats, with_context
from gats_mm.models.languages import minilm_component
from gats_mm.models.vit import ViT
from gats_mm.paths import DEFAULT_VIT
from gats_mm.train import distributed
from gats_mm.train.optim import optimizer_step, warmup_schedule
from gats_mm.train.run import Run
from gats_mm.world.language import FAMILIES


class Windows(NamedTuple):
    """A batch of windows: text, text_mask [B, L]; frames {camera: [B, W, 256]}; actions
    [B, W, 2]; valid [B, W]; drop [B]; effector, named, goal and reference [B, W, 2] (zeros
    where the demonstrations hold none; reference NaN where the instruction names one block);
    family [B], the episode's index in FAMILIES; untold [B] bool, windows told zeros in place of
    the privileged state (None: none)."""

    text: torch.Tensor
    text_mask: torch.Tensor
    frames: dict[str, torch.Tensor]
    actions: torch.Tensor
    valid: torch.Tensor
    drop: torch.Tensor
    effector: torch.Tensor
    named: torch.Tensor
    goal: torch.Tensor
    reference: torch.Tensor
    family: torch.Tensor
    untold: torch.Tensor | None = None

    def part(self, rows: slice, device: torch.device) -> Windows:
        """The windows ``rows`` (a rank's share of a global batch) on ``device``."""
        return Windows(*(
            {k: v[rows].to(device) for k, v in field.items()} if isinstance(field, dict)
            else None if field is None else field[rows].to(device)
            for field in self
        ))  # fmt: skip


class Episodes:
    """Episodes of a :class:`Demos` (the ones trained on, or held out), cut into windows."""

    def __init__(
        self,
        demos: Demos,
        episodes: list[dict],
        cameras: tuple[str, ...],
        window: int,
        tokenize: Callable,
        weights: np.ndarray | None = None,
        untold: np.ndarray | None = None,
    ):
        if not episodes:
            raise ValueError("no successful demonstrations to train on")
        self.demos, self.episodes, self.window, self.weights, self.untold = demos, episodes, window, weights, untold
        self.camera_index = [demos.cameras.index(c) for c in cameras]
        self.cameras = cameras
        self.tokenize = tokenize  # texts -> ids, mask (the agent's language model's tokenizer)

    def batch(self, picks: list[tuple[int, int]], drop: np.ndarray, frames: bool = True) -> Windows:
        """Windows of ``window`` steps: (episode, first step) per sample; ``drop`` [B] bool. With
        ``frames`` False the windows hold no frames and no instruction (``frames`` {}, ``text``
        and ``text_mask`` [B, 0]): what reads only the state and actions need not gather them."""
        b, w = len(picks), self.window
        cameras = self.cameras if frames else ()
        codes = np.zeros((b, w, len(cameras), self.demos.codes.shape[-1]), dtype=np.int64)
        actions = np.zeros((b, w, 2), dtype=np.int64)
        positions = {name: np.zeros((b, w, 2), dtype=np.float32) for name in ("effector", *POSITIONS)}
        valid = np.zeros((b, w), dtype=bool)
        for i, (e, first) in enumerate(picks):
            episode = self.episodes[e]
            n = min(w, episode["length"] - first)
            rows = slice(episode["start"] + first, episode["start"] + first + n)
            if frames:
                codes[i, :n] = self.demos.codes[rows][:, self.camera_index]
            actions[i, :n] = self.demos.actions[rows]
            for name, array in positions.items():
                if getattr(self.demos, name) is not None:
                    array[i, :n] = getattr(self.demos, name)[rows]
            valid[i, :n] = True
        if frames:
            text, text_mask = self.tokenize([self.episodes[e]["instruction"] for e, _ in picks])
        else:
            text, text_mask = torch.zeros(b, 0, dtype=torch.long), torch.zeros(b, 0, dtype=torch.bool)
        return Windows(
            text,
            text_mask,
            {c: torch.from_numpy(codes[:, :, k]) for k, c in enumerate(cameras)},
            torch.from_numpy(actions),
            torch.from_numpy(valid),
            torch.from_numpy(drop),
            *(torch.from_numpy(array) for array in positions.values()),
            torch.tensor([FAMILIES.index(self.episodes[e]["family"]) for e, _ in picks]),
        )

    def sample(self, rng: np.random.Generator, batch_size: int, drop: float, frames: bool = True) -> Windows:
        """``batch_size`` windows, each ending at a uniformly drawn step of an episode drawn
        uniformly, or with probabilities ``weights`` [episodes] when given; the instruction dropped
        with probability ``drop``, and with ``untold`` [episodes] given, each window told zeros
        with its episode's probability (``Windows.untold``); ``frames`` as :meth:`batch` takes it."""
        picks = []
        n = len(self.episodes)
        drawn = rng.integers(n, size=batch_size) if self.weights is None else rng.choice(n, batch_size, p=self.weights)
        for e in drawn:
            last = int(rng.integers(self.episodes[e]["length"]))
            picks.append((int(e), max(0, last - self.window + 1)))
        b = self.batch(picks, rng.random(batch_size) < drop, frames)
        if self.untold is None:
            return b
        return b._replace(untold=torch.from_numpy(rng.random(batch_size) < self.untold[drawn]))

    def chunks(self, batch_size: int) -> list[Windows]:
        """Every step of every episode once, in consecutive windows (validation)."""
        picks = [(e, first) for e, ep in enumerate(self.episodes) for first in range(0, ep["length"], self.window)]
        no_drop = np.zeros(batch_size, dtype=bool)
        return [
            self.batch(picks[i : i + batch_size], no_drop[: len(picks[i : i + batch_size])])
            for i in range(0, len(picks), batch_size)
        ]


def privileged_state(agent: Agent, b: Windows) -> torch.Tensor | None:
    """What ``agent`` is told of the windows ``b`` [B, W, P] (None when it is told nothing;
    zeros for the windows ``b.untold`` marks)."""
    if not agent.privileged_parts:
        return None
    family = b.family[:, None].expand(b.valid.shape)
    state = told.encode(agent.privileged_parts, b.named, b.goal, b.reference, family)
    return state if b.untold is None else state.masked_fill(b.untold[:, None, None], 0.0)


def effector_state(agent: Agent, b: Windows) -> torch.Tensor:
    """The effector's positions [B, W, 2] the agent reads in the windows ``b``: zeros in the
    windows ``b.untold`` marks, for an agent with ``untold_effector``."""
    if b.untold is None or not agent.untold_effector:
        return b.effector
    return b.effector.masked_fill(b.untold[:, None, None], 0.0)


def loss_steps(b: Windows, perception_split: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
    """The steps [B, W] bool that the action loss and the finder's losses count: every valid
    step, and those whose instruction was not dropped; with ``perception_split``, of those only
    the told windows' for the action and only the untold windows' (``b.untold``) for the finder."""
    acts, finds = b.valid, b.valid & ~b.drop[:, None]
    if not perception_split:
        return acts, finds
    return acts & ~b.untold[:, None], finds & b.untold[:, None]


def referenced(b: Windows, keep: torch.Tensor) -> torch.Tensor:
    """The steps of ``keep`` [B, W] whose instruction names a reference block (its position finite)."""
    return keep & b.reference.isfinite().all(-1)


def finder_losses(found: Found, b: Windows, keep: torch.Tensor) -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
    """The finder's cross-entropies over the steps ``keep`` [B, W] selects, each as (its sum, the
    number of terms it is a mean over): ``find_loss`` (the patches, one term a step),
    ``locate_loss`` (the named block's bins, one a step and axis), with a goal read-out
    ``aim_loss``, and with reference read-outs ``reference_find_loss`` and
    ``reference_locate_loss`` (over the steps whose instruction names a second block)."""
    steps = keep.sum()
    losses = {
        "find_loss": (find_loss(found.patches, b.named, keep, "sum"), steps),
        "locate_loss": (locate_loss(found.located, b.named, keep, "sum"), 2 * steps),
    }
    if found.aimed is not None:
        losses["aim_loss"] = (locate_loss(found.aimed, b.goal, keep, "sum"), 2 * steps)
    if found.reference_patches is not None:
        two = referenced(b, keep)
        losses["reference_find_loss"] = (find_loss(found.reference_patches, b.reference, two, "sum"), two.sum())
        losses["reference_locate_loss"] = (
            locate_loss(found.reference_located, b.reference, two, "sum"),
            2 * two.sum(),
        )
    return losses


@torch.no_grad()
def validation(agent: Agent, batches: list[Windows], find: bool = False, untold: bool = False) -> dict[str, float]:
    """Mean loss per step and exact-action accuracy (both bins right) over held-out windows;
    with ``find``, also the finder's losses (:func:`finder_losses`, prefixed ``val_``, each a mean
    per step over the steps it covers) and how often its likeliest patch lies on the named block
    (``val_find_hit``; :func:`gats_mm.agent.find.find_hits`) and on the reference block
    (``val_reference_find_hit``, over the steps whose instruction names one). All of these are
    measured told the privileged state, if the agent is told one; with ``untold`` the finder's
    hits are measured again told zeros, as :meth:`Agent.perceive` runs it
    (``val_untold_find_hit``, ``val_untold_reference_find_hit``)."""
    agent.eval()
    totals: dict[str, float] = {}
    counts: dict[str, int] = {}

    def add(name: str, total: float, count: int) -> None:  # a sum of ``count`` terms
        totals[name], counts[name] = totals.get(name, 0.0) + total, counts.get(name, 0) + count

    device = next(agent.parameters()).device
    for b in batches:
        b = b.part(slice(None), device)
        out = agent(
            b.text,
            b.text_mask,
            b.frames,
            b.valid,
            effector=b.effector,
            find=find,
            privileged=privileged_state(agent, b),
        )
        logits, found = out if find else (out, None)
        steps = int(b.valid.sum())
        add("val_loss", agent.loss(logits, b.actions, b.valid, "sum").item(), 2 * steps)  # one term a step and axis
        add("val_action_accuracy", (logits.argmax(-1) == b.actions).all(-1)[b.valid].sum().item(), steps)
        if found is None:
            continue
        for name, (total, count) in finder_losses(found, b, b.valid).items():
            add("val_" + name, total.item(), int(count))
        add_hits(add, "val_", found, b)
        if untold:
            blind = b._replace(untold=torch.ones_like(b.valid[:, 0]))
            _, found = agent(b.text, b.text_mask, b.frames, b.valid, effector=effector_state(agent, blind), find=True,
                             privileged=privileged_state(agent, blind))  # fmt: skip
            add_hits(add, "val_untold_", found, b)
    agent.train()
    return {name: total / counts[name] for name, total in totals.items() if counts[name]}


def add_hits(add: Callable[[str, float, int], None], prefix: str, found: Found, b: Windows) -> None:
    """Count how often the finder's likeliest patch lies on the named block (``find_hit``) and on
    the reference block (``reference_find_hit``, over the steps whose instruction names one) into
    ``add(prefix + name, hits, steps)``."""
    add(prefix + "find_hit", find_hits(found.patches, b.named, b.valid).item(), int(b.valid.sum()))
    if found.reference_patches is not None:
        two = referenced(b, b.valid)
        add(prefix + "reference_find_hit", find_hits(found.reference_patches, b.reference, two).item(), int(two.sum()))


def fit_state_head(
    agent: Agent,
    train: Episodes,
    rng: np.random.Generator,
    steps: int,
    device: torch.device,
    progress: bool = True,
    batch_size: int = 512,
    lr: float = 1e-3,
) -> None:
    """Fit the agent's state head (:class:`gats_mm.agent.privileged.StateHead`) alone to the
    demonstrations' actions, ``steps`` Adam steps of ``batch_size`` windows, told their state (no
    window is told zeros here), before the run trains it with the rest. It reads no frame and no
    instruction, so the windows gather none and a step costs a small MLP's, and it sees every
    frame many times where the run, at a handful of windows a step, sees each about once. The
    progress bar shows the loss (the mean over both axes)."""
    head = agent.state_head
    optimizer = torch.optim.Adam(head.parameters(), lr=lr)
    bar = tqdm(range(steps), desc="state head", disable=not progress or not distributed.is_main())
    for step in bar:
        b = train.sample(rng, batch_size, 0.0, frames=False)._replace(untold=None).part(slice(None), device)
        effector = b.effector if agent.proprioception is not None else None
        loss = agent.loss(head(effector, privileged_state(agent, b)), b.actions, b.valid)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        if step % 50 == 0 or step == steps - 1:
            bar.set_postfix(loss=f"{loss.item():.3f}")


def check_positions(
    recorded: Demos, demos: str, named: bool, goal: bool, reference: bool, flags: str = "the finder's flags"
) -> None:
    """Refuse to train what needs positions (a finder's read-outs, or ``flags``) that ``recorded``
    (from the folders ``demos``) does not hold."""
    needed = zip(POSITIONS, (named, goal, reference), strict=True)
    lacking = [name for name, need in needed if need and getattr(recorded, name) is None]
    if lacking:
        raise ValueError(f"{demos} holds no {' or '.join(lacking)} positions (recorded by an older version); add "
                         f"them with gats-mm agent add-positions DIR, or train without {flags}")  # fmt: skip


def trainable(episode: dict) -> bool:
    """Whether training uses an episode of a folder after the first: successful, or a state
    labelled by the expert (:mod:`gats_mm.agent.dagger`, :mod:`gats_mm.agent.views`)."""
    return episode["success"] or episode.get("relabelled", False)


def split_episodes(recorded: Demos, sizes: Sequence[int], val_episodes: int) -> tuple[list[list[dict]], list[dict]]:
    """(trained on, per folder; held out) episodes of ``recorded``, the concatenation of folders of
    ``sizes`` episodes: the first folder's last ``val_episodes`` successful ones are held out, its
    other successful ones and every later folder's successful or relabelled ones are trained on."""
    starts = np.cumsum([0, *sizes])
    parts = [recorded.episodes[a:b] for a, b in itertools.pairwise(starts)]
    good = [e for e in parts[0] if e["success"]]
    if len(good) <= val_episodes:
        raise ValueError(f"{len(good)} successful episodes in the first folder, need more than --val-episodes "
                         f"{val_episodes}")  # fmt: skip
    more = [[e for e in part if trainable(e)] for part in parts[1:]]
    return [good[: len(good) - val_episodes], *more], good[len(good) - val_episodes :]


def folder_weights(trained_on: list[list[dict]], shares: Sequence[float]) -> np.ndarray:
    """Probabilities [episodes] that draw each folder's episodes ``shares`` of the time (a folder
    with no episode to train on gets none), uniformly within it."""
    if len(shares) != len(trained_on) or min(shares) < 0 or not sum(shares):
        raise ValueError(
            f"--shares: one weight >= 0 per --demos folder ({len(trained_on)}), not all 0; got {list(shares)}"
        )
    weights = np.concatenate(
        [np.full(len(part), share / max(len(part), 1)) for part, share in zip(trained_on, shares, strict=True)]
    )
    return weights / weights.sum()


def build_agent(
    vit: str | Path = DEFAULT_VIT,
    cameras: tuple[str, ...] = ("top",),
    steer_vision: bool = True,
    context: int = 4,
    tokens_per_step: int = 8,
    actor: dict | None = None,
    gats: dict | None = None,
    language: str = "lm",
    proprioception: bool = True,
    find: bool = False,
    find_goal: bool = False,
    find_reference: bool = False,
    find_bins: int | None = None,
    keypoint: bool = False,
    privileged: Sequence[str] = (),
    find_final: bool = False,
    state_head: int | None = None,
    state_head_only: bool = False,
) -> Agent:
    """A fresh agent on the pretrained ViT at ``vit``: its LM (or MiniLM, ``language="minilm"``)
    and vision model (with a frame ``context``) frozen, an action model (:func:`action_model`
    arguments ``actor``, reading the effector's position with ``proprioception``) and a GATS
    (:func:`agent_gats` arguments ``gats``; the cameras' recency embeddings start at the vision
    model's patch grid unless ``gats`` says ``frame_grid=None``) from scratch; with ``find``, a
    finder of the named block (:mod:`gats_mm.agent.find`), reading its goal too with ``find_goal``
    and the reference block with ``find_reference``, its position read-outs in ``find_bins`` bins
    per axis (None: the action's); with ``keypoint``, the action stream is fed where the finder
    marks the named block, and with ``privileged`` parts it is told them; with ``find_final``
    the finder reads the camera's final states; ``state_head``: the hidden width of a state head,
    told the ``privileged`` parts alone with ``state_head_only`` (:class:`gats_mm.agent.policy.Agent`)."""
    pretrained = ViT.from_pretrained(vit)
    lm = pretrained.lm if language == "lm" else minilm_component()
    actor_model = action_model(**({"context": context} | (actor or {})))
    return Agent(
        lm,
        with_context(pretrained.vision, context),
        actor_model,
        agent_gats(
            lm.width,
            pretrained.vision.width,
            actor_model.width,
            cameras=cameras,
            frame_tokens=pretrained.image_tokens,
            tokens_per_step=tokens_per_step,
            steer_vision=steer_vision,
            **({"frame_grid": pretrained.vision.config["patch_grid"]} | (gats or {})),
        ),
        tokens_per_step=tokens_per_step,
        vit_path=vit,
        language=language,
        proprioception=proprioception,
        find=find,
        find_goal=find_goal,
        find_reference=find_reference,
        find_bins=find_bins,
        keypoint=keypoint,
        privileged=privileged,
        find_final=find_final,
        state_head=state_head,
        state_head_only=state_head_only,
    )


def train_agent(
    demos: str | Path | Sequence[str | Path],
    out: str | Path,
    vit: str | Path = DEFAULT_VIT,
    steps: int = 1500,
    seed: int = 0,
    batch_size: int = 16,
    window: int = 4,
    context: int = 4,
    lr: float = 1e-3,
    warmup: int = 100,
    instruction_drop: float = 0.02,
    steer_vision: bool = True,
    cameras: tuple[str, ...] | None = None,
    actor: dict | None = None,
    gats: dict | None = None,
    val_episodes: int = 64,
    log_every: int = 100,
    save_every: int = 250,
    log: str | Path = "runs/agent/log.jsonl",
    resume: bool = False,
    progress: bool = True,
    language: str = "lm",
    proprioception: bool = True,
    init: str | Path | None = None,
    find_weight: float = 0.0,
    find_goal: bool = False,
    find_reference: bool = False,
    find_bins: int | None = None,
    keypoint: bool = False,
    shares: Sequence[float] | None = None,
    privileged: Sequence[str] = (),
    privileged_drop: float | Sequence[float] = 0.0,
    perception_split: bool = False,
    untold_effector: bool = False,
    find_final: bool = False,
    state_head: int | None = None,
    state_head_steps: int = 0,
    state_head_only: bool = False,
) -> Agent:
    """Train an agent on the demonstrations in ``demos`` (a folder, or several: module
    docstring; ``shares``: the share of training windows drawn from each, by default their
    share of the episodes) and save it in ``out``. ``cameras``
    defaults to every camera the demonstrations recorded; ``context``: the frames the vision and
    action models see (the paper's 4); ``language``: the frozen instruction encoder, the ViT's
    LM or MiniLM (:data:`gats_mm.models.languages.LANGUAGES`); ``proprioception``: the action model reads
    the effector's position (which the demonstrations must hold); ``init``: an agent checkpoint to
    start from (a curriculum's earlier stage, e.g. trained on scenes of fewer blocks), whose
    configuration then replaces ``vit``, ``steer_vision``, ``context``, ``actor``, ``gats``,
    ``language`` and ``proprioception`` (an ``init`` without a finder gets a fresh one when
    ``find_weight`` > 0); ``find_weight``: the weight of the finder's loss (module docstring);
    ``find_goal``: the finder also reads where the named block is to go; ``find_reference``: it
    also finds the instruction's second block; ``find_bins``: the position bins per axis of the
    finder's read-outs (None: the action's ``BINS``); ``keypoint``: the action stream is fed where
    the finder marks the named block (an ``init`` without it gets a fresh one); ``privileged``:
    parts of the simulator's state the action model is told (:mod:`gats_mm.agent.privileged`; an
    ``init`` must be told the same); ``privileged_drop``: the probability that a training window
    is told zeros in place of that state, so that the finder also learns to mark the blocks in
    the frame alone, as a goal-estimating rollout asks of it (:meth:`Agent.perceive`; validation
    is always told, and the finder's hits are measured untold too), one for every folder or one
    per folder (1 for :mod:`gats_mm.agent.views`, whose windows then train the finder alone);
    ``perception_split``: the windows told zeros train the finder alone and the told ones the
    policy alone (the action loss counts only told windows, the finder's losses only untold
    ones), so that the policy never learns to act blind and the finder never learns to read the
    told state back; ``untold_effector``: those windows are told zeros in place of the effector's
    position too (:class:`gats_mm.agent.policy.Agent`; an ``init`` keeps its own unless this is
    set); ``find_final``: the finder reads the top camera's final states, not its activations as
    the last GATS layer gathers them (an ``init`` must agree); ``state_head``: give the agent a
    state head of this hidden width (:class:`gats_mm.agent.privileged.StateHead`; an ``init``
    without one gets a fresh one, which starts at zero); ``state_head_steps``: before the run,
    fit the state head alone for this many steps (:func:`fit_state_head`); ``state_head_only``: the
    told state goes to the state head alone, not into the action tokens (an ``init`` must agree;
    :class:`gats_mm.agent.policy.Agent`); ``log_every``: steps between validations."""
    if min(steps, batch_size, window, log_every) < 1:
        raise ValueError("--steps, --batch-size, --window and --val-every must be >= 1")
    if find_weight < 0:
        raise ValueError(f"--find-weight must be >= 0, got {find_weight}")
    if (find_goal or find_reference) and not find_weight:
        raise ValueError("--find-goal and --find-reference are read-outs of the finder: give it a --find-weight > 0")
    if (find_bins is not None or find_final) and not find_weight:
        raise ValueError("--find-bins and --find-final shape the finder: give it a --find-weight > 0")
    if keypoint and not find_weight:
        raise ValueError("--keypoint reads where the finder marks the named block: give it a --find-weight > 0")
    if not 0 <= instruction_drop <= 1:
        raise ValueError(f"the instruction drop probability must lie in [0, 1], got {instruction_drop}")
    folders = [Path(demos)] if isinstance(demos, str | Path) else [Path(d) for d in demos]
    if not folders:
        raise ValueError("--demos: name at least one demonstrations folder")
    drops = np.atleast_1d(privileged_drop).astype(float).tolist()
    if len(drops) == 1:
        drops *= len(folders)
    if len(drops) != len(folders) or not all(0 <= d <= 1 for d in drops) or (any(drops) and not privileged):
        raise ValueError(f"--privileged-drop: one probability in [0, 1], or one per --demos folder "
                         f"({len(folders)}), and it needs --privileged; got {privileged_drop}")  # fmt: skip
    if untold_effector and not any(drops):
        raise ValueError("--untold-effector tells the untold windows zeros for the effector too: it needs a "
                         "--privileged-drop above 0")  # fmt: skip
    if state_head_steps < 0 or (state_head_steps and state_head is None):
        raise ValueError(f"--state-head-steps fits a state head: give it a --state-head width; got {state_head_steps}")
    if perception_split and not (any(drops) and min(drops) < 1 and find_weight):
        raise ValueError("--perception-split shares the windows between policy and finder: it needs a "
                         "--privileged-drop above 0 and below 1 for some folder, and a --find-weight > 0")  # fmt: skip
    parts = [Demos(d) for d in folders]
    recorded, demos = Demos.concatenate(parts), ", ".join(map(str, folders))
    space = (recorded.request["bins"], recorded.request["max_delta"])
    if space != (BINS, MAX_DELTA):
        raise ValueError(
            f"{demos} was recorded with {space[0]} bins of ±{space[1]}; this action space is {BINS} of ±{MAX_DELTA}"
        )
    cameras = tuple(cameras or recorded.cameras)
    unknown = set(cameras) - set(recorded.cameras)
    if unknown:
        raise ValueError(f"{demos} holds no frames of cameras {sorted(unknown)}; it has {list(recorded.cameras)}")
    if init is None and proprioception and recorded.effector is None:
        raise ValueError(f"{demos} holds no effector positions (recorded by an older version); record it again "
                         "or train without proprioception")  # fmt: skip
    find = find_weight > 0
    privileged = told.check(privileged)
    check_positions(recorded, demos, find, find_goal, find_reference)
    check_positions(recorded, demos, *(part in privileged for part in POSITIONS), flags="--privileged")
    trained_on, held = split_episodes(recorded, [len(part) for part in parts], val_episodes)
    weights = folder_weights(trained_on, shares) if shares is not None else None
    device, rows = distributed.init(), distributed.rows(batch_size)
    rng = np.random.default_rng(seed)
    torch.manual_seed(seed)
    if init is None:
        agent = build_agent(vit, cameras, steer_vision, context, actor=actor, gats=gats, language=language,
                            proprioception=proprioception, find=find, find_goal=find_goal,
                            find_reference=find_reference, find_bins=find_bins, keypoint=keypoint,
                            privileged=privileged, find_final=find_final, state_head=state_head,
                            state_head_only=state_head_only)  # fmt: skip
    else:
        agent = Agent.from_pretrained(init).train()
        if agent.cameras != cameras:
            raise ValueError(f"{init} reads cameras {list(agent.cameras)}; training on {list(cameras)}")
        if agent.proprioception is not None and recorded.effector is None:
            raise ValueError(f"{init} reads the effector's position, which {demos} does not hold")
        if agent.privileged_parts != privileged:
            raise ValueError(
                f"{init} is told {list(agent.privileged_parts)} of the state; --privileged says {list(privileged)}"
            )
        if state_head_only != agent.state_head_only:
            where = "the state head alone" if agent.state_head_only else "its action tokens too"
            raise ValueError(f"{init} tells its state to {where}: give --state-head-only exactly when it does")
        if find_final != agent.find_final:
            raise ValueError(f"{init}'s finder reads the camera's {'final' if agent.find_final else 'gathered'} "
                             f"states; --find-final {'is not' if agent.find_final else 'is'} given")  # fmt: skip
        if find and agent.finder is None:
            bins = agent.bins if find_bins is None else find_bins
            agent.finder = Finder(agent.vision.width, agent.actor.width, bins, find_goal, find_reference)
        elif find_bins is not None and agent.finder is not None and agent.finder.bins != find_bins:
            raise ValueError(f"{init}'s finder reads {agent.finder.bins} position bins, not --find-bins {find_bins}")
        if find_goal and agent.finder.aim is None:
            agent.finder.add_goal()
        if find_reference and agent.finder.reference_patches is None:
            agent.finder.add_reference()
        if state_head is not None and agent.state_head is None:
            agent.add_state_head(state_head)
        elif state_head is not None and agent.state_head.hidden != state_head:
            raise ValueError(f"{init}'s state head is {agent.state_head.hidden} wide, not --state-head {state_head}")
        if keypoint or agent.keypoint is not None:  # its reference's too, if the finder has just got one
            agent.add_keypoint()
        if find:  # the read-outs the checkpoint brings train too
            finder = agent.finder
            check_positions(recorded, demos, True, finder.aim is not None, finder.reference_patches is not None)
    if untold_effector and agent.proprioception is None:
        raise ValueError("--untold-effector: this agent does not read the effector's position")
    agent.untold_effector = agent.untold_effector or untold_effector
    untold = np.concatenate([np.full(len(part), d) for part, d in zip(trained_on, drops, strict=True)])
    train = Episodes(recorded, [e for part in trained_on for e in part], cameras, window, agent.tokenize, weights,
                     untold if any(drops) else None)  # fmt: skip
    held_out = Episodes(recorded, held, cameras, window, agent.tokenize).chunks(64) if val_episodes else []

    agent.to(device)
    trained = [p for p in agent.parameters() if p.requires_grad]
    optimizer = torch.optim.Adam(trained, lr=lr)
    schedule = warmup_schedule(optimizer, warmup, steps)
    save = functools.partial(agent.save_pretrained, out)
    run = Run(steps, agent, optimizer, schedule, rng, log, save, resume, save_every, progress=progress)

    def losses(b: Windows) -> dict[str, torch.Tensor]:
        """This rank's part of the global batch's mean losses (:func:`distributed.share`)."""
        out = agent(b.text, b.text_mask, b.frames, b.valid, b.drop, effector_state(agent, b), find,
                    privileged_state(agent, b))  # fmt: skip
        logits, found = out if find else (out, None)
        acts, finds = loss_steps(b, perception_split)
        parts = {"loss": distributed.share(agent.loss(logits, b.actions, acts, "sum"), 2 * acts.sum())}
        if find:
            aids = finder_losses(found, b, finds)
            parts |= {name: distributed.share(total, count) for name, (total, count) in aids.items()}
        return parts

    if state_head_steps and not run.done:
        fit_state_head(agent, train, np.random.default_rng([seed, 1]), state_head_steps, device, progress)
    objective = distributed.wrap(agent, losses, unused=True)
    for step in run:
        b = train.sample(rng, batch_size, instruction_drop)
        parts = objective(b.part(rows, device))
        aids = sum(value for name, value in parts.items() if name != "loss")
        norm = optimizer_step(parts["loss"] + find_weight * aids, optimizer, schedule, step)
        validate = (
            functools.partial(validation, agent, held_out, find, find and any(drops))
            if held_out and (step % log_every == 0 or step == steps)
            else None
        )
        run.record(step, {k: v.item() for k, v in parts.items()}, norm, batch_size, validate)
        run.end_of(step)
    return agent.eval()
