"""A thin LightningModule: the mapper and the objective; Adam with a warm-up + cosine schedule."""

from __future__ import annotations

import math

import lightning as L
import torch

from snapseg.model import NeuralMapper

from .config import PretrainConfig
from .data import Example
from .objective import PoseObjective

VAL_PREFIXES = ("val", "trainval")  # validation dataloader 0: the val split; 1: train maps scored the same way


def lr_factor(step: int, max_steps: int, schedule: str = "half-cosine", warmup: int = 0) -> float:
    """Learning-rate multiplier at ``step``: a linear warm-up over ``warmup`` steps, then
    ``half-cosine`` (the paper: 1 for the first half of training, cosine decay to 0 over the second) or
    ``cosine`` (cosine decay to 0 from the end of the warm-up to ``max_steps``)."""
    if step < warmup:
        return (step + 1) / warmup
    start = max(warmup, max_steps // 2) if schedule == "half-cosine" else warmup
    if step < start:
        return 1.0
    return 0.5 * (1 + math.cos(math.pi * min(1.0, (step - start) / max(1, max_steps - start))))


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
            loss, m = self.objective(self.mapper, ex, train=train, generator=generator, step=self.global_step)
            losses.append(loss)
            for k, v in m.items():
                metrics.setdefault(k, []).append(v.float())
        loss = torch.stack(losses).mean()
        n = len(batch)
        log = dict(batch_size=n, sync_dist=not train, add_dataloader_idx=False)
        self.log(f"{prefix}/objective", loss, prog_bar=train, **log)
        for k, v in metrics.items():
            self.log(f"{prefix}/{k}", torch.stack(v).mean(), prog_bar=k == "recall_2m_5deg" and prefix != "trainval", **log)
        return loss

    def training_step(self, batch: list[Example], batch_idx: int) -> torch.Tensor:
        return self._step(batch, True, "train")

    def validation_step(self, batch: list[Example], batch_idx: int, dataloader_idx: int = 0) -> None:
        g = torch.Generator(device=self.device).manual_seed(self.config.seed * 100_003 + batch_idx)
        self._step(batch, False, VAL_PREFIXES[dataloader_idx], generator=g)

    def configure_optimizers(self):
        cfg = self.config
        groups = [{"params": list(self.mapper.parameters()), "lr": cfg.lr},
                  {"params": [self.objective.log_temperature], "lr": cfg.temperature_lr or cfg.lr}]
        opt = torch.optim.Adam(groups)
        sched = torch.optim.lr_scheduler.LambdaLR(
            opt, lambda s: lr_factor(s, cfg.max_steps, cfg.lr_schedule, cfg.warmup_steps))
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step"}}
