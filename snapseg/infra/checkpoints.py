"""Lightning helpers shared by the training stages: checkpoints, RNG states, quiet logs (Lightning is
imported by whoever imports this module).

:class:`AtomicCheckpointIO` writes Lightning checkpoints like every other output; :func:`rng_states` /
:func:`set_rng_states` carry the process's random states through a checkpoint; :func:`read_checkpoint`
loads one on the CPU or names the file and the problem; :class:`LastCheckpoint` keeps a run's last.ckpt
current.
"""

from __future__ import annotations

import io
import logging
import random
from pathlib import Path

import lightning as L
import numpy as np
import torch
from lightning.pytorch.plugins.io import TorchCheckpointIO

from .atomic import write_bytes
from .errors import InputError


def quiet_lightning_logs() -> None:
    """Lightning's info lines (accelerators, tips, distributed set-up) off stderr: a run's stderr holds
    warnings and, on failure, the one error line."""
    for name in ("lightning.pytorch", "lightning.fabric"):
        logging.getLogger(name).setLevel(logging.WARNING)


class AtomicCheckpointIO(TorchCheckpointIO):
    """Checkpoints serialised in memory, then a temporary file, fsync, rename, fsync of the folder. A failed
    write (disk full: OutputError naming the file) leaves the previous checkpoint of that name intact."""

    def save_checkpoint(self, checkpoint: dict, path, storage_options=None) -> None:
        buf = io.BytesIO()
        torch.save(checkpoint, buf)
        write_bytes(path, buf.getvalue())


def read_checkpoint(path: Path) -> dict:
    """Load a Lightning checkpoint on the CPU; InputError naming it if it is truncated, empty or not one."""
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 -- zip, pickle and EOF errors of torch.load have no common type
        raise InputError(path, f"unreadable checkpoint ({type(e).__name__}: {e})") from None
    if not isinstance(ckpt, dict) or "state_dict" not in ckpt or "global_step" not in ckpt:
        raise InputError(path, "not a Lightning checkpoint (no state_dict / global_step)")
    return ckpt


def rng_states() -> dict:
    """The process's random states (torch CPU and CUDA, numpy, Python), in types that
    ``torch.load(weights_only=True)`` accepts."""
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    return {
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
        "numpy": [kind, torch.from_numpy(keys.astype(np.int64)), pos, has_gauss, cached],
        "python": random.getstate(),
    }


def set_rng_states(states: dict) -> None:
    """Restore what :func:`rng_states` saved."""
    torch.set_rng_state(states["torch"])
    if states["cuda"] and torch.cuda.is_available() and len(states["cuda"]) == torch.cuda.device_count():
        torch.cuda.set_rng_state_all(states["cuda"])
    kind, keys, pos, has_gauss, cached = states["numpy"]
    np.random.set_state((kind, keys.numpy().astype(np.uint32), pos, has_gauss, cached))
    version, internal, gauss = states["python"]
    random.setstate((version, tuple(internal), gauss))


class LastCheckpoint(L.Callback):
    """Writes ``path`` (a run's last.ckpt) when training ends and, with ``at_epoch_end``, at every epoch's
    end, unless a checkpoint of that step was just written. Called on every rank (DDP).

    At the end: ModelCheckpoint writes last.ckpt only when it checkpoints, so a run whose last step is not
    a checkpoint step would train its tail again on a rerun. At epoch ends: an epoch-end checkpoint is the
    one Lightning resumes exactly (a mid-epoch one restarts the epoch's data)."""

    def __init__(self, path: str | Path, at_epoch_end: bool = False):
        self.path, self.at_epoch_end = Path(path), at_epoch_end
        self._saved_step: int | None = None

    def _save(self, trainer: L.Trainer) -> None:
        if self._saved_step != trainer.global_step:
            trainer.save_checkpoint(self.path)
            self._saved_step = trainer.global_step

    def on_train_epoch_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if self.at_epoch_end:
            self._save(trainer)

    def on_train_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self._save(trainer)
