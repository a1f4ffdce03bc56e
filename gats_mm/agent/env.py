"""The agent's environment (paper section 4.1, Language-Table on our tabletop): blocks on the
MuJoCo table, a cylindrical end effector pushed around by 2-D delta actions, one instruction per
episode, success judged from simulator state.

``TableEnv`` has a Gymnasium-style API (no Gymnasium dependency)::

    env = TableEnv(blocks=4, size=64, cameras=("top",), split="val")
    obs, info = env.reset(seed=0)              # obs = {"top": uint8 [64, 64, 3]}
    obs, reward, terminated, truncated, info = env.step(np.array([0.1, 0.0]))  # a float delta
    obs, reward, terminated, truncated, info = env.step_bins(np.array([8, 4]))  # the same, as bins

- **Action**: the change of the effector's target position, float [2] in table units, clipped
  to +-``MAX_DELTA`` per axis (``gats_mm.agent.actions``); ``step_bins`` takes int bins [2]
  instead. The target stays on the table ([-1, 1]^2: at the edge half the effector is in view,
  which lets it get behind a block in a corner) and the effector's position actuators follow
  it, pushing blocks through contacts.
- **Control**: 5 Hz; each step runs ``SUBSTEPS`` = 50 physics steps of ``TIMESTEP`` = 4 ms.
  The World's own 2 ms would take twice as long (physics is about half of a step's time), and
  4 ms changes nothing that matters: blocks at rest drift 1.5e-5 units in 5 s at either, and the
  expert succeeds as often (well inside MuJoCo's contact time constant of 20 ms, and the
  effector's actuators, 45 rad/s, are stable at 0.18 rad per step).
- **Observation**: ``{camera: uint8 [size, size, 3]}`` for each of ``cameras`` ("top", the
  orthographic top-down view, and/or "side", an oblique perspective one), taken after the step;
  ``cameras=()`` renders nothing (``{}``: state-only episodes, for the expert's statistics).
- **Reward** 1.0 on success, else 0.0; ``terminated`` on success (``gats_mm.agent.tasks``);
  ``truncated`` after ``max_steps`` steps without it.
- **info**: "instruction" (text), "goal" (a ``language.Goal``), "family", "scene" (the blocks
  now), "start_scene", "effector" ((x, y) now), "success", "seed" and "step".

Episodes. ``reset(seed=s)`` draws everything from ``default_rng([s, SPLIT_IDS[split], 0, 2])``
(a stream no dataset image or corpus text uses): ``blocks`` distinct blocks of the split's
colour x shape combinations (``train`` and ``val``: the 30 training ones, ``test``: all 36),
placed by ``description.sample_scene``; the family, uniform over those the block count allows
(``options={"family": f}`` fixes it; the draw is made either way, so the scene stays the same);
the instruction (``language.instruction``); the effector's start, a point of the table clear of
every block. The same seed gives the same frames, instruction and, for the same actions, the
same physics. ``reset()`` without a seed takes the next seed from the stream of the
environment's own ``seed``.

A user's instruction: ``options={"instruction": text}`` parses it (``language.parse_instruction``,
``ParseError`` if the grammar cannot read it) and draws, from the same stream, a scene holding
the blocks it names (whatever the split: "red star" is a held-out combination) and others of the
split's combinations, redrawn until the task is neither done already nor impossible, as
``language.instruction`` ensures for its own instructions.
"""

from __future__ import annotations

import numpy as np

from gats_mm.agent.actions import MAX_DELTA, from_bins
from gats_mm.agent.tasks import success
from gats_mm.world.description import BLOCK_RADIUS, MAX_BLOCKS, Block, Scene, sample_scene
from gats_mm.world.language import (
    _PAIR_FAMILIES,
    _SIDE_STEPS,
    DIRECTION_STEPS,
    FAMILIES,
    Goal,
    Instruction,
    _in_grid,
    instruction,
    parse_instruction,
)
from gats_mm.world.scene import CAMERAS, EFFECTOR_RADIUS, World
from gats_mm.world.splits import ALL_COMBOS, SPLIT_IDS, TRAIN_COMBOS

CONTROL_HZ = 5
TIMESTEP = 0.004  # s, the environment's physics step (the World's default is 2 ms)
SUBSTEPS = 50  # physics steps per control step: 0.2 s
MAX_STEPS = 50
EFFECTOR_REACH = 1.0  # the effector's centre stays on the table, [-1, 1]^2
START_CLEARANCE = BLOCK_RADIUS + EFFECTOR_RADIUS + 0.05  # effector start to any block centre


def episode_rng(split: str, seed: int) -> np.random.Generator:
    """The random stream of episode ``seed`` of a split."""
    if split not in SPLIT_IDS:
        raise ValueError(f"unknown split {split!r}; known: {', '.join(SPLIT_IDS)}")
    if seed < 0:
        raise ValueError(f"episode seeds must be >= 0, got {seed}")
    return np.random.default_rng([seed, SPLIT_IDS[split], 0, 2])


class TableEnv:
    """The tabletop with an end effector; see the module docstring for the API."""

    def __init__(
        self,
        blocks: int = 4,
        size: int = 64,
        max_steps: int = MAX_STEPS,
        cameras: tuple[str, ...] = ("top",),
        split: str = "train",
        seed: int | None = None,
    ):
        if not 1 <= blocks <= MAX_BLOCKS:
            raise ValueError(f"blocks must be from 1 to {MAX_BLOCKS}, got {blocks}")
        if any(c not in CAMERAS for c in cameras) or len(set(cameras)) != len(cameras):
            raise ValueError(f"cameras must be distinct names among {', '.join(CAMERAS)}, got {cameras}")
        if max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {max_steps}")
        episode_rng(split, 0)  # validates the split
        self.blocks, self.max_steps, self.cameras, self.split = blocks, max_steps, tuple(cameras), split
        self.families = tuple(f for f in FAMILIES if blocks >= (2 if f in _PAIR_FAMILIES else 1))
        self.world = World(size, max_blocks=blocks)
        self.world.model.opt.timestep = TIMESTEP
        self._seeds = np.random.default_rng(seed)
        self._info: dict | None = None

    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        """Start episode ``seed`` (drawn when None); ``options={"family": f}`` fixes its family.
        ``options={"instruction": text}`` gives the episode a user's instruction instead (see the
        module docstring); its family is the one the grammar reads."""
        seed = int(self._seeds.integers(2**31)) if seed is None else int(seed)
        instr, scene, family, start = self.episode(seed, options)
        self.world.set_scene(scene)
        self.world.place_effector(*start)
        self.target = start
        self._info = {
            "instruction": instr.text,
            "goal": instr.goal,
            "family": family,
            "scene": scene,
            "start_scene": scene,
            "effector": self.world.effector(),
            "success": False,
            "seed": seed,
            "step": 0,
        }
        return self._observe(), dict(self._info)

    def episode(self, seed: int, options: dict | None = None) -> tuple[Instruction, Scene, str, np.ndarray]:
        """What :meth:`reset` with ``seed`` and ``options`` starts, without touching the
        simulator: the instruction, the start scene, the family and the effector's start (x, y)."""
        options = options or {}
        rng = episode_rng(self.split, seed)
        if "instruction" in options:
            instr = Instruction(options["instruction"], parse_instruction(options["instruction"]))
            scene, family = self._scene_for(instr.goal, rng), instr.goal.family
        else:
            scene = sample_scene(rng, self.blocks, self._combos)
            family = self.families[int(rng.integers(len(self.families)))]
            family = options.get("family", family)
        if family not in self.families:
            raise ValueError(f"family {family!r} is not one of {', '.join(self.families)} ({self.blocks} blocks)")
        if "instruction" not in options:
            instr = instruction(family, scene, rng)
        centres = np.array([(b.x, b.y) for b in scene.blocks])
        while True:
            start = rng.uniform(EFFECTOR_RADIUS - 1, 1 - EFFECTOR_RADIUS, size=2)  # wholly in view
            if np.linalg.norm(centres - start, axis=1).min() >= START_CLEARANCE:
                return instr, scene, family, start

    @property
    def _combos(self) -> list[tuple[str, str]]:
        return ALL_COMBOS if self.split == "test" else TRAIN_COMBOS

    def _scene_for(self, goal: Goal, rng: np.random.Generator, tries: int = 1000) -> Scene:
        """A scene of ``self.blocks`` blocks, the goal's among them, where the goal is to do."""
        if len(goal.blocks) > self.blocks:
            raise ValueError(f"the instruction names {len(goal.blocks)} blocks, the scene has {self.blocks}")
        others = [c for c in self._combos if c not in goal.blocks]
        for _ in range(tries):
            drawn = sample_scene(rng, self.blocks, others).blocks
            named = tuple(Block(c, s, b.x, b.y, b.yaw) for (c, s), b in zip(goal.blocks, drawn, strict=False))
            scene = Scene(named + drawn[len(named) :])
            if goal.family == "block2absolutelocation":
                possible = named[0].cell != goal.target
            elif goal.family == "block2relativelocation":
                possible = _in_grid(named[0].cell, DIRECTION_STEPS[goal.target])
            elif goal.family == "block2block_relative_location":
                possible = _in_grid(named[1].cell, _SIDE_STEPS[goal.target])
            else:
                possible = True
            if possible and not success(goal, scene, scene):
                return scene
        raise RuntimeError(f"no scene in {tries} draws suits {goal}")

    def step(self, action: np.ndarray) -> tuple[dict, float, bool, bool, dict]:
        """Move the effector's target by ``action`` (float [2], table units, clipped to
        +-MAX_DELTA per axis) and simulate one control step (0.2 s)."""
        if self._info is None:
            raise RuntimeError("call reset() before step()")
        delta = np.clip(np.asarray(action, dtype=np.float64).reshape(2), -MAX_DELTA, MAX_DELTA)
        self.target = np.clip(self.target + delta, -EFFECTOR_REACH, EFFECTOR_REACH)
        self.world.move_effector(*self.target)
        self.world.step(SUBSTEPS)
        info = self._info
        info["scene"] = self.world.scene()
        info["effector"] = self.world.effector()
        info["success"] = success(info["goal"], info["start_scene"], info["scene"])
        info["step"] += 1
        truncated = not info["success"] and info["step"] >= self.max_steps
        return self._observe(), float(info["success"]), info["success"], truncated, dict(info)

    def step_bins(self, bins: np.ndarray) -> tuple[dict, float, bool, bool, dict]:
        """``step`` with the action given as bins int [2] (``actions.from_bins``)."""
        return self.step(from_bins(bins))

    def _observe(self) -> dict[str, np.ndarray]:
        return {camera: self.world.render(camera) for camera in self.cameras}

    def close(self) -> None:
        self.world.close()
