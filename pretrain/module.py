"""A thin LightningModule: the mapper and the objective; Adam with a constant-then-cosine schedule."""

from __future__ import annotations

import math

import lightning as L
import torch

from snapseg.model import NeuralMapper

from .config import PretrainConfig
from .data import Example
from .objective import PoseObjective


def lr_factor(step: int, max_steps: int) -> float:
    """1 for the first half of training, then cosine decay to 0 at ``max_steps``."""
    half = max_steps // 2
    if step < half:
        return 1.0
    return 0.5 * (1 + math.cos(math.pi * min(1.0, (step - half) / max(1, max_steps - half))))


class PretrainModule(L.LightningModule):
    def __init__(self, config: PretrainConfig):
        super().__init__()
        self.config = config
        self.save_hyperparameters({"config": config.to_dict()})
        self.mapper = NeuralMapper(config.mapper)
        self.objective = PoseObjective(config)

    def _step(self, batch: list[Example], train: bool, prefix: str, generator=None) -> torch.Tensor:
        losses, metrics = [], {}
        for ex in batch:
            loss, m = self.objective(self.mapper, ex, train=train, generator=generator)
            losses.append(loss)
            for k, v in m.items():
                metrics.setdefault(k, []).append(v.float())
        loss = torch.stack(losses).mean()
        n = len(batch)
        self.log(f"{prefix}/loss", loss, batch_size=n, sync_dist=not train, prog_bar=True)
        for k, v in metrics.items():
            self.log(f"{prefix}/{k}", torch.stack(v).mean(), batch_size=n, sync_dist=not train,
                     prog_bar=k == "recall_2m_5deg")
        return loss

    def training_step(self, batch: list[Example], batch_idx: int) -> torch.Tensor:
        return self._step(batch, True, "train")

    def validation_step(self, batch: list[Example], batch_idx: int) -> None:
        g = torch.Generator(device=self.device).manual_seed(self.config.seed * 100_003 + batch_idx)
        self._step(batch, False, "val", generator=g)

    def configure_optimizers(self):
        opt = torch.optim.Adam(self.parameters(), lr=self.config.lr)
        steps = self.config.max_steps
        sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: lr_factor(s, steps))
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step"}}
