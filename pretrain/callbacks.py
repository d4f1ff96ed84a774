"""Run-folder exports: the mapper (safetensors + JSON) at each new best validation and at the end; the
sharing of a DDP rank's error."""

from __future__ import annotations

import json
import math
import signal
from pathlib import Path

import lightning as L

from snapseg.data.outputs import PretrainRun
from snapseg.infra.atomic import write_json
from snapseg.infra.errors import InputError, OutputError, SnapsegError


def export(pl_module: L.LightningModule, folder: Path) -> None:
    """folder/mapper.safetensors + mapper.json, and folder/objective.json with the learned
    ``log_temperature`` and ``clip_negative_scores`` (localization scores poses the same way). ``folder``: a
    run folder or its last/ (the same names, :class:`PretrainRun`)."""
    pl_module.mapper.save(folder)
    write_json(
        PretrainRun(Path(folder)).objective,
        {
            "log_temperature": float(pl_module.objective.log_temperature.detach()),
            "clip_negative_scores": pl_module.objective.config.clip_negative_scores,
        },
    )


class ExportMapper(L.Callback):
    """Writes RUN/mapper.* (+ objective.json) when ``monitor`` (lower is better) improves or ties (or at
    the end when there is no monitor), and RUN/last/ the same at the end of training. Rank zero only."""

    def __init__(self, run_dir: str | Path, monitor: str | None):
        self.run, self.monitor = PretrainRun(Path(run_dir)), monitor
        self.best = math.inf

    def on_validation_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if self.monitor is None or trainer.sanity_checking:
            return
        value = trainer.callback_metrics.get(self.monitor)
        if value is not None and float(value) <= self.best:  # ties go to the later, longer-trained mapper
            self.best = float(value)
            if trainer.is_global_zero:
                export(pl_module, self.run.root)

    def on_train_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if not trainer.is_global_zero:
            return
        export(pl_module, self.run.last)
        if self.monitor is None or not self.run.mapper.exists():
            export(pl_module, self.run.root)

    def state_dict(self) -> dict:
        return {"best": self.best}

    def load_state_dict(self, state: dict) -> None:
        self.best = float(state.get("best", math.inf))


class ShareErrors(L.Callback):
    """DDP: a project error (``SnapsegError``) raised on any rank reaches the user as that rank's one line.

    The failing rank records it in ``folder/rank<N>.json`` before it exits; the other ranks then fail in
    their next collective (or the launcher kills them), and :meth:`recorded` gives every rank the first
    recorded error to raise instead of its own consequence. Rank 0 ends the ranks it launched as soon as it
    fails, so none is left waiting in a collective."""

    def __init__(self, folder: str | Path):
        self.folder = Path(folder)

    def on_exception(self, trainer: L.Trainer, pl_module: L.LightningModule, exception: BaseException) -> None:
        if trainer.world_size < 2:
            return
        if isinstance(exception, SnapsegError):
            write_json(
                self.folder / f"rank{trainer.global_rank}.json",
                {"kind": type(exception).__name__, "path": exception.path, "problem": exception.problem},
            )
        launcher = trainer.strategy.launcher
        if trainer.global_rank == 0 and hasattr(launcher, "procs"):  # the subprocess launcher's children
            launcher.kill(signal.SIGKILL)

    def recorded(self) -> SnapsegError | None:
        """The error of the lowest rank that recorded one, or None."""
        kinds = {c.__name__: c for c in (InputError, OutputError)}
        for path in sorted(self.folder.glob("rank*.json"), key=lambda p: int(p.stem[4:])):
            try:
                d = json.loads(path.read_text())
                return kinds.get(d["kind"], InputError)(d["path"], d["problem"])
            except (OSError, ValueError, KeyError):
                continue
        return None
