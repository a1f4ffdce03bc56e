"""The bookkeeping every recipe's loop shares: exact resume, the JSON-lines log, periodic saves
and the progress bar with its ETA.

The log has one JSON line per optimiser step: the step, its losses, the gradient norm, the
learning rate and the throughput (items per second of that step), and on validation steps the
validation figures too (:meth:`Run.record`).

A recipe builds its model, optimiser, schedule and batch generator from the seed as if starting
afresh, then hands them to :class:`Run`. With ``resume`` the newest intact state
(:mod:`gats_mm.train.state`) is restored into them, the log is cut back to that step, and the
loop continues from the next step: the run ends with exactly the weights an uninterrupted run of
the same seed reaches. States live in ``<log>.states/`` (``runs/vit/log.states/`` by default),
never in the checkpoint folder, which holds only ``config.json`` and ``model.safetensors``.

Under torchrun (:mod:`gats_mm.train.distributed`) every rank runs the same loop: each restores
the same state, the logged figures are averaged over the ranks, and only rank 0 writes (the log,
the checkpoint, the states, the progress bar); the ranks wait for each other after restoring and
at the end, so no rank reads what rank 0 is still writing.
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from gats_mm.train import distributed
from gats_mm.train.state import clear_states, load_latest, save_state

_PLANNED = "run_steps"


class RunFinished(ValueError):
    """A resume of a run that already reached its last step: nothing to do."""


# saved beside the recipe's counters: the steps the run was started for


class Run:
    """One run of ``steps`` optimiser steps.

    Args:
        model: the module whose ``state_dict`` holds everything trained.
        optimizer, schedule: as built for a fresh run.
        rng: the numpy generator that draws the batches (the data position).
        log: the JSON-lines log; its states folder is ``<log>.states``.
        resume: restore the newest intact state first (a fresh start if there is none).
        save_every: save the checkpoint (``save``) and the run's state every this many steps
            and at the end. keep: how many states to keep.
    """

    def __init__(
        self,
        steps: int,
        model: nn.Module,
        optimizer: torch.optim.Optimizer,
        schedule: torch.optim.lr_scheduler.LRScheduler,
        rng: np.random.Generator,
        log: str | Path,
        save: Callable[[], object],
        resume: bool = False,
        save_every: int = 250,
        keep: int = 3,
        progress: bool = True,
    ):
        if save_every < 1:
            raise ValueError("save_every must be >= 1")
        self.steps, self.save_every, self.keep, self.progress = steps, save_every, keep, progress
        self.model, self.optimizer, self.schedule, self.rng, self.save = model, optimizer, schedule, rng, save
        self.log = Path(log)
        self.states = self.log.with_name(self.log.name + ".states")
        self.done, self.extra = 0, {}  # steps already run (restored), the recipe's saved counters
        restored = load_latest(self.states, model, optimizer, schedule, rng) if resume else None
        if restored is not None:
            self.done, self.extra = restored[0], dict(restored[1])
            planned = self.extra.pop(_PLANNED, steps)
            if self.done >= steps:
                raise RunFinished(f"{self.states}: the run already reached step {self.done} of {steps}")
            if planned != steps and distributed.is_main():
                print(
                    f"resume: this run was planned for {planned} steps and now runs to {steps}; its learning-rate "
                    f"schedule is spread over {steps} from step {self.done + 1}, unlike an uninterrupted run of "
                    f"either length",
                    file=sys.stderr,
                )
        elif distributed.is_main():
            if resume:
                print(f"resume: no saved state in {self.states}; starting from step 0", file=sys.stderr)
            clear_states(self.states)  # a fresh run: an earlier run's states must never be resumed
        self._file = None  # the log, open on rank 0 only
        if distributed.is_main():
            self.log.parent.mkdir(parents=True, exist_ok=True)
            kept = [line for line in self._logged() if json.loads(line)["step"] <= self.done] if self.done else []
            self._file = open(self.log, "w")  # noqa: SIM115 (closed when the loop ends)
            self._file.writelines(kept)
            self._file.flush()
        # Every rank has read its state before rank 0 writes the next one, and they agree on it.
        reached = distributed.gather(torch.tensor([self.done], device=distributed.device())).tolist()
        if len(set(reached)) > 1:
            raise RuntimeError(f"{self.states}: the ranks restored steps {reached}; every rank must see these states")

    def __iter__(self) -> Iterator[int]:
        """The steps still to run, 1-based, with a progress bar; the log closes at the end, and
        every rank waits there until rank 0 has written the last checkpoint."""
        steps = range(self.done + 1, self.steps + 1)
        bar = self.progress and distributed.is_main()
        try:
            for step in tqdm(steps, initial=self.done, total=self.steps, unit="step") if bar else steps:
                distributed.same_random_state()
                self._started = time.perf_counter()
                yield step
            distributed.barrier()
        finally:
            if self._file is not None:
                self._file.close()

    def record(
        self,
        step: int,
        losses: dict[str, float],
        grad_norm: float,
        items: int,
        validate: Callable[[], dict] | None = None,
    ) -> None:
        """Log step ``step``: its ``losses`` (averaged over the ranks), gradient norm, learning
        rate, ``items`` (images, texts, of the global batch) per second over the step, and, when
        ``validate`` is given, its figures (it runs after the step is timed, on rank 0 only)."""
        if distributed.is_distributed():
            values = distributed.mean(
                torch.tensor(list(losses.values()), dtype=torch.float64, device=distributed.device())
            )
            losses = dict(zip(losses, values.tolist(), strict=True))
        if not distributed.is_main():
            return
        seconds = time.perf_counter() - self._started
        record = {"step": step, **losses, "grad_norm": grad_norm, "lr": self.schedule.get_last_lr()[0]}
        record["items_per_s"] = items / seconds if seconds > 0 else None
        self._file.write(json.dumps(record | (validate() if validate else {})) + "\n")
        self._file.flush()

    def end_of(self, step: int, extra: dict | None = None) -> None:
        """Call after each optimiser step: saves on schedule (rank 0). ``extra`` (JSON) is what the
        recipe needs back on resume (e.g. running counters)."""
        if distributed.is_main() and (step % self.save_every == 0 or step == self.steps):
            self.save()
            extra = {**(extra or {}), _PLANNED: self.steps}
            save_state(self.states, step, self.model, self.optimizer, self.schedule, self.rng, extra, self.keep)

    def _logged(self) -> list[str]:
        """The log's whole lines; a last line without its newline is one a kill cut short."""
        try:
            lines = self.log.read_text().splitlines(keepends=True)
        except FileNotFoundError:
            return []
        return [line for line in lines if line.endswith("\n") and line.strip()]
