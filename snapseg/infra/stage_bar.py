"""The one progress bar of a training stage (pretraining, fine-tuning).

It shows the few numbers a user watches: the step out of the steps the budget allows, the metrics the stage
marks for the bar (``self.log(..., prog_bar=True)``: the training loss, a recall, the last validation loss
with its chance level) and the time left. Under a time budget (``max_time``) the expected number of steps is
re-estimated from the measured step rate, so the bar's time left is the budget's. On a terminal it is a tqdm
bar; elsewhere a plain line every :data:`snapseg.infra.progress.LINE_SECONDS` (see
:func:`snapseg.infra.progress.bar`). ``-v`` also logs every metric after each validation; all of them are
in the run's CSV and TensorBoard logs.

Lightning is imported at the top: only training code imports this module.
"""

from __future__ import annotations

import time

import lightning as L
from lightning.pytorch.callbacks import Timer

from .progress import bar, log


def bar_text(metrics: dict[str, float]) -> str:
    """``metrics`` (name -> value) as the bar shows them; ``<x>/loss`` beside ``<x>/loss_chance`` reads
    ``<x>/loss 13.2 (chance 14.98)``."""
    parts = []
    for k, v in sorted(metrics.items()):
        if k.endswith("/loss_chance") and k[: -len("_chance")] in metrics:
            continue
        chance = metrics.get(f"{k}_chance")
        parts.append(f"{k} {v:.4g}" + (f" (chance {chance:.4g})" if chance is not None else ""))
    return ", ".join(parts)


def _scalars(values: dict) -> dict[str, float]:
    return {k: float(v) for k, v in values.items() if getattr(v, "numel", lambda: 1)() == 1}


class StageBar(L.Callback):
    """A bar named ``desc`` over the fit's steps (see the module docstring)."""

    def __init__(self, desc: str):
        self.desc = desc
        self._bar = None
        self._t0, self._step0 = 0.0, 0

    def on_train_start(self, trainer: L.Trainer, module: L.LightningModule) -> None:
        if not trainer.is_global_zero:
            return
        self._t0, self._step0 = time.monotonic(), trainer.global_step
        total = trainer.max_steps if trainer.max_steps and trainer.max_steps > 0 else None
        self._bar = bar(total=total, initial=trainer.global_step, desc=self.desc, unit="step", dynamic_ncols=True)

    def expected_steps(self, trainer: L.Trainer) -> int | None:
        """The step the run will end at: ``max_steps``, or sooner where the time budget ends it first (the
        steps of the time left at the rate measured in this fit)."""
        total = trainer.max_steps if trainer.max_steps and trainer.max_steps > 0 else None
        timer = next((c for c in trainer.callbacks if isinstance(c, Timer)), None)
        done, spent = trainer.global_step - self._step0, time.monotonic() - self._t0
        left_s = timer.time_remaining("train") if timer is not None else None
        if left_s is None or done <= 0 or spent <= 0:
            return total
        by_time = trainer.global_step + int(left_s * done / spent)
        return by_time if total is None else min(total, by_time)

    def on_train_batch_end(self, trainer: L.Trainer, module: L.LightningModule, outputs, batch, batch_idx) -> None:
        if self._bar is None:
            return
        total = self.expected_steps(trainer)
        if total is not None:
            self._bar.total = max(total, trainer.global_step)
        self._bar.set_postfix_str(bar_text(_scalars(trainer.progress_bar_metrics)), refresh=False)
        self._bar.update(trainer.global_step - self._bar.n)

    def on_validation_end(self, trainer: L.Trainer, module: L.LightningModule) -> None:
        if trainer.is_global_zero and not trainer.sanity_checking:
            shown = ", ".join(f"{k} {v:.4g}" for k, v in sorted(_scalars(trainer.callback_metrics).items()))
            log.debug(f"step {trainer.global_step}: {shown}")

    def _close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None

    def on_train_end(self, trainer: L.Trainer, module: L.LightningModule) -> None:
        self._close()

    def on_exception(self, trainer: L.Trainer, module: L.LightningModule, exception: BaseException) -> None:
        self._close()
