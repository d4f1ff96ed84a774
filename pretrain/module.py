"""A thin LightningModule: the mapper and the objective; Adam with a warm-up + cosine schedule."""

from __future__ import annotations

import math
import time
from dataclasses import replace

import lightning as L
import torch

from snapseg.infra.checkpoints import rng_states, set_rng_states
from snapseg.model import NeuralMapper

from .config import PretrainConfig
from .datamodule import Example, map_tile
from .objective import PoseObjective

VAL_PREFIXES = ("val", "trainval")  # validation dataloader 0: the val split; 1: train maps scored the same way


def lr_factor(
    step: int, max_steps: int, schedule: str = "half-cosine", warmup: int = 0, progress: float | None = None
) -> float:
    """Learning-rate multiplier at ``step``: a linear warm-up over ``warmup`` steps, then
    ``half-cosine`` (the paper: 1 for the first half of training, cosine decay to 0 over the second) or
    ``cosine`` (cosine decay to 0 from the end of the warm-up to the end). ``progress`` in [0, 1] is the
    share of training done (default ``step / max_steps``; a time-budgeted run passes its share of time)."""
    if step < warmup:
        return (step + 1) / warmup
    p = min(1.0, step / max(1, max_steps) if progress is None else progress)
    start = max(0.5 if schedule == "half-cosine" else 0.0, warmup / max(1, max_steps))
    if p < start:
        return 1.0
    return 0.5 * (1 + math.cos(math.pi * min(1.0, (p - start) / max(1e-9, 1 - start))))


class PretrainModule(L.LightningModule):
    def __init__(self, config: PretrainConfig, time_budget_s: float | None = None):
        """``time_budget_s``: a wall-time budget (``--max-minutes``); the schedule then ends with whichever
        of the step and time budgets runs out first."""
        super().__init__()
        self.config = config
        self.save_hyperparameters({"config": config.to_dict()})
        # drawn from the global RNG (seeded by the trainer), backbone weights loaded: the mapper that
        # NeuralMapper.fresh(config.mapper, config.seed) rebuilds as the ImageNet-init control
        self.mapper = NeuralMapper(config.mapper)
        self.objective = PoseObjective(config)
        self.time_budget_s = time_budget_s
        self._elapsed_before = 0.0  # training seconds of earlier attempts (from the checkpoint)
        self._started: float | None = None

    def on_train_start(self) -> None:
        self._started = time.monotonic()

    def elapsed_s(self) -> float:
        return self._elapsed_before + (0.0 if self._started is None else time.monotonic() - self._started)

    def progress(self, step: int) -> float:
        """Share of training done at ``step``: of the step budget, or of the time budget if that is further."""
        p = step / max(1, self.config.max_steps)
        if self.time_budget_s:
            p = max(p, self.elapsed_s() / self.time_budget_s)
        return min(1.0, p)

    def on_save_checkpoint(self, checkpoint: dict) -> None:
        checkpoint["train_elapsed_s"] = self.elapsed_s()
        checkpoint["rng_states"] = rng_states()

    def on_load_checkpoint(self, checkpoint: dict) -> None:
        self._elapsed_before = float(checkpoint.get("train_elapsed_s", 0.0))
        if "rng_states" in checkpoint:
            set_rng_states(checkpoint["rng_states"])

    def _step(self, batch: list[Example], train: bool, prefix: str, generator=None) -> torch.Tensor:
        """The batch's loss (the mean over its examples); each metric is logged as a mean over the queries it
        averages (``queries``, or ``view_queries`` for ``view_*``), so that an example with one query left over
        weighs one query, not a map."""
        losses, metrics = [], {}
        for ex in batch:
            loss, m = self.objective(self.mapper, ex, train=train, generator=generator, step=self.global_step)
            losses.append(loss)
            counts = {k: float(m.pop(k)) for k in ("queries", "view_queries")}
            for k, v in m.items():
                w = counts["view_queries" if k.startswith("view_") else "queries"]
                metrics.setdefault(k, []).append((v.float(), w))
        loss = torch.stack(losses).mean()
        log = dict(sync_dist=not train, add_dataloader_idx=False)
        self.log(f"{prefix}/objective", loss, prog_bar=train, batch_size=len(batch), **log)
        for k, items in metrics.items():
            total = sum(w for _, w in items)
            if total == 0:  # per-map values (temperature, cross-modal): a mean over maps
                items, total = [(v, 1.0) for v, _ in items], len(items)
            value = sum(v * w for v, w in items) / total
            bar = (k == "recall_2m_5deg" and prefix != "trainval") or (k in ("loss", "loss_chance") and prefix == "val")
            self.log(f"{prefix}/{k}", value, prog_bar=bar, batch_size=max(1, round(total)), **log)
        return loss

    def training_step(self, batch: list[Example], batch_idx: int) -> torch.Tensor:
        return self._step(self.train_grid(batch), True, "train")

    def train_grid(self, batch: list[Example]) -> list[Example]:
        """The batch on the grid of this step: ``fine_cell`` over the last ``fine_cell_share`` of training."""
        cfg = self.config
        if cfg.fine_cell is None or self.progress(self.global_step) < 1 - cfg.fine_cell_share:
            return batch
        return [replace(ex, tile=map_tile(ex.tile, cfg.fine_cell)) for ex in batch]

    def validation_step(self, batch: list[Example], batch_idx: int, dataloader_idx: int = 0) -> None:
        g = torch.Generator(device=self.device).manual_seed(self.config.seed * 100_003 + batch_idx)
        self._step(batch, False, VAL_PREFIXES[dataloader_idx], generator=g)

    def configure_optimizers(self):
        cfg = self.config
        groups = [
            {"params": list(self.mapper.parameters()), "lr": cfg.lr},
            {"params": [self.objective.log_temperature], "lr": cfg.temperature_lr or cfg.lr},
        ]
        opt = torch.optim.Adam(groups)
        sched = torch.optim.lr_scheduler.LambdaLR(
            opt, lambda s: lr_factor(s, cfg.max_steps, cfg.lr_schedule, cfg.warmup_steps, self.progress(s))
        )
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step"}}
