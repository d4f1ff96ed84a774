"""Fine-tuning callbacks: keeping the best state by validation loss."""

from __future__ import annotations

import copy
import math

import lightning as L


class KeepBest(L.Callback):
    """Keeps (in memory, and in checkpoints) the trainable state with the lowest ``val/loss``; :meth:`restore`
    loads it. Without validation, the last state is kept."""

    def __init__(self, monitor: str = "val/loss"):
        self.monitor = monitor
        self.best: float = math.inf
        self.best_step: int | None = None
        self.state: dict | None = None
        self.history: list[dict] = []

    def on_validation_epoch_end(self, trainer: L.Trainer, module: L.LightningModule) -> None:
        if trainer.sanity_checking or self.monitor not in trainer.callback_metrics:
            return
        value = float(trainer.callback_metrics[self.monitor])
        self.history.append({"step": int(trainer.global_step), "val_loss": value})
        if value < self.best:
            self.best, self.best_step = value, int(trainer.global_step)
            self.state = copy.deepcopy(module.state_dict())

    def state_dict(self) -> dict:
        return {"best": self.best, "best_step": self.best_step, "state": self.state, "history": self.history}

    def load_state_dict(self, state: dict) -> None:
        self.best, self.best_step, self.state, self.history = (
            state["best"],
            state["best_step"],
            state["state"],
            state["history"],
        )

    def restore(self, module: L.LightningModule, trainer: L.Trainer) -> None:
        if self.state is None:
            self.best_step = int(trainer.global_step)
            return
        module.load_state_dict(self.state)
