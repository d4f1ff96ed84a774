"""One training run's lifecycle, shared by the training stages (pretraining, fine-tuning).

:class:`RunLifecycle` owns the run folder's policy; a stage subclasses it and fills in only its parts: its
folder contract (:class:`RunFolder`: :class:`snapseg.data.outputs.PretrainRun` or ``FinetuneRun``), the
settings a resume must match (its identity), its runtime keys and vocabulary, and at fit time its module,
data, callbacks and Trainer options.

The policy:

- **plan** (:meth:`RunLifecycle.plan`, before anything is written): a folder counts as *started* once it
  holds a readable checkpoint. ``last.ckpt`` is resumed if its folder's identity equals the new one but for
  the runtime keys (which may change, with a note); another identity is refused (``refuse_other_settings``)
  or discarded to train afresh. An unreadable ``last.ckpt`` is an InputError naming it unless ``fallback``
  (then: the newest readable of the stage's other checkpoints, or afresh).
- **prepare** (launching rank only, under the folder's lock): a not-started folder's by-products (what an
  attempt writes) are removed, and so are the temporaries of killed writers.
- **fit**: the identity file is written, the Trainer fits; a failure before the first checkpoint leaves no
  partial output (:meth:`RunLifecycle.discard_if_not_started`: the by-products, and the folder itself if this
  run created it and nothing else is there).
- **the Trainer** (:meth:`RunLifecycle.trainer`): CSV logs under logs/ (a resume writes version N+1),
  TensorBoard events under tensorboard/, checkpoints written atomically, one progress bar, quiet
  Lightning logs.

Lightning is imported at the top: only training code imports this module.
"""

from __future__ import annotations

import shutil
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import lightning as L
from lightning.pytorch.loggers import CSVLogger, TensorBoardLogger

from .atomic import read_json, remove_temporaries, write_json
from .checkpoints import AtomicCheckpointIO, quiet_lightning_logs, read_checkpoint
from .errors import InputError
from .progress import bars_enabled, log
from .runlock import is_launching_rank
from .stage_bar import StageBar

# Lightning warnings that do not hold for these runs, each with its reason
UNFOUNDED_WARNINGS = (
    # an epoch with fewer batches than log_every (a small dataset's pretraining epoch; fine-tuning's last epoch,
    # which holds the steps left over): logging counts steps across epochs, so metrics are still written
    r"The number of training batches \(\d+\) is smaller than the logging",
    # a resume writes its checkpoints into the run's own checkpoints/ folder, by design
    r"Checkpoint directory .* exists and is not empty",
    # both stages' loaders are resumable: they rebuild the rest of the run's draw from the trainer's global step
    # (tests/pretrain/test_pretrain_train.py, tests/e2e/test_faults.py: a resumed run equals an uninterrupted one)
    r"You're resuming from a checkpoint that ended before the epoch ended",
    # a rerun of a finished run resumes at its last step: the rest of its draw is empty and it trains nothing, by
    # design (an empty train split is refused before any fit: InputError in both stages' data)
    r"Total length of `\w+` across ranks is zero",
    # torch's pytree deprecation, raised inside Lightning (2.6) at every fit with torch 2.13: not the user's concern
    r".*LeafSpec",
)


class RunFolder(Protocol):
    """The paths of a training run's folder contract (:class:`snapseg.data.outputs.TrainingRun`)."""

    @property
    def root(self) -> Path: ...
    @property
    def checkpoints(self) -> Path: ...
    @property
    def last_checkpoint(self) -> Path: ...
    @property
    def logs(self) -> Path: ...
    @property
    def tensorboard(self) -> Path: ...
    @property
    def resume_identity(self) -> Path: ...
    @property
    def by_products(self) -> tuple[Path, ...]: ...


@dataclass
class Resume:
    """What to do with a run folder: ``checkpoint`` to resume from (None: start afresh) and notes for the
    user (cleaned leftovers, changed runtime keys, a fallback checkpoint, a discarded run)."""

    checkpoint: Path | None
    notes: list[str]


def readable_checkpoints(paths: list[Path]) -> list[tuple[int, Path]]:
    """(global step, path) of the readable checkpoints among ``paths``, newest step first (last.ckpt first
    among equals)."""
    out = []
    for p in paths:
        try:
            out.append((int(read_checkpoint(p)["global_step"]), p))
        except InputError:
            pass
    return sorted(out, key=lambda sp: (-sp[0], sp[1].name != "last.ckpt"))


def config_diff(old: dict, new: dict) -> list[str]:
    """Dotted keys whose values differ (nested keys as ``<key>.<sub>``)."""
    keys = []
    for k in sorted(set(old) | set(new)):
        a, b = old.get(k), new.get(k)
        if isinstance(a, dict) and isinstance(b, dict):
            keys += [f"{k}.{sub}" for sub in config_diff(a, b)]
        elif a != b:
            keys.append(k)
    return keys


def remove_paths(paths: tuple[Path, ...]) -> None:
    for p in paths:
        shutil.rmtree(p) if p.is_dir() else p.unlink(missing_ok=True)


class RunLifecycle:
    """The lifecycle of one training run in ``folder`` whose resumable identity is ``identity`` (a JSON
    document, kept in ``folder.resume_identity``). Subclasses set the class attributes below and may
    override :meth:`note` and :meth:`on_failure`."""

    runtime_keys: frozenset[str] = frozenset()  # identity keys that may change on resume (with a note)
    refuse_other_settings: bool = True  # another identity: refused (True) or discarded, training afresh
    other_settings: str = "of other settings"  # how a discarded run's checkpoint is described in its note
    other_checkpoints: bool = True  # the stage keeps checkpoints beside last.ckpt (fallback candidates)
    afresh: str = "start"  # the verb of the messages: "rerun ... to start afresh", "starting afresh"
    note_leftovers: bool = True  # say which by-products of a not-started attempt are removed

    def __init__(self, folder: RunFolder, identity: dict, fallback: bool = False):
        """``fallback``: resume from the newest readable checkpoint (or afresh) when last.ckpt is unreadable."""
        self.folder, self.identity, self.fallback = folder, identity, fallback
        self.created = not Path(folder.root).exists()
        quiet_lightning_logs()

    # ---------------------------------------------------------------- the parts a stage may fill in
    def note(self, text: str) -> None:
        """Show one note to the user (a logged line on stderr)."""
        log.info(f"note: {text}")

    def on_failure(self) -> BaseException | None:
        """Called on every rank when fitting fails, before the folder is cleaned: an error to raise instead."""
        return None

    # ---------------------------------------------------------------- plan
    def plan(self) -> Resume:
        """Decide how the folder is (re)used; InputError (nothing changed) when it cannot be."""
        notes: list[str] = []
        last = self.folder.last_checkpoint
        if not self.refuse_other_settings and last.is_file() and not self._same_identity():
            notes.append(f"{last} is {self.other_settings}: {self.afresh}ing afresh")
            return Resume(None, notes)
        checkpoint = self._checkpoint(notes)
        if checkpoint is None:
            left = [p.name for p in self.folder.by_products if p.exists()]
            if left and self.note_leftovers:
                notes.append(
                    f"{self.folder.root} held no checkpoint (an attempt that stopped before its first one): "
                    f"removed {left}"
                )
            return Resume(None, notes)
        if self.refuse_other_settings:
            notes += self._runtime_changes()
        return Resume(checkpoint, notes)

    def _same_identity(self) -> bool:
        try:
            return read_json(self.folder.resume_identity) == self.identity
        except InputError:
            return False

    def _others(self) -> list[Path]:
        ckpt_dir, last = self.folder.checkpoints, self.folder.last_checkpoint
        if not (self.other_checkpoints and ckpt_dir.is_dir()):
            return []
        return sorted(p for p in ckpt_dir.glob("*.ckpt") if not p.name.startswith(".") and p != last)

    def _checkpoint(self, notes: list[str]) -> Path | None:
        """The checkpoint to resume: last.ckpt, else (none, or unreadable with ``fallback``) the newest readable
        other one."""
        last, others = self.folder.last_checkpoint, self._others()
        if not last.is_file():
            good = readable_checkpoints(others)
            return good[0][1] if good else None
        try:
            read_checkpoint(last)
            return last
        except InputError as e:
            good = readable_checkpoints(others)
            if not self.fallback:
                alt = f"resume from {good[0][1]} (step {good[0][0]})" if good else f"{self.afresh} afresh"
                raise InputError(last, f"{e.problem}; rerun with --fallback-checkpoint to {alt}") from None
            if good:
                how = f"resuming from {good[0][1]} (step {good[0][0]})"
            elif self.other_checkpoints:
                how = f"no other readable checkpoint, {self.afresh}ing afresh"
            else:
                how = f"{self.afresh}ing afresh"
            notes.append(f"{last} is unreadable: {how}")
            return good[0][1] if good else None

    def _runtime_changes(self) -> list[str]:
        """Refuse another identity (but for the runtime keys); a note naming the changed runtime keys."""
        saved = self.folder.resume_identity
        if not saved.exists():
            raise InputError(saved, "missing beside the run's checkpoints; use a new --out")
        old = read_json(saved)
        diff = config_diff(old, self.identity)
        refused = [k for k in diff if k not in self.runtime_keys]
        if refused:
            raise InputError(
                saved,
                f"the run folder was made with another config (differs in {refused}); "
                "use a new --out or the same model and objective options",
            )
        if not diff:
            return []
        changes = ", ".join(f"{k} {old.get(k)} -> {self.identity.get(k)}" for k in diff)
        return [f"resuming with changed runtime settings: {changes}"]

    # ---------------------------------------------------------------- folder changes
    def prepare(self, plan: Resume) -> None:
        """Apply a plan (launching rank; call it while holding the folder's lock): clear a not-started folder's
        by-products and the temporaries of killed writers, then show the plan's notes."""
        if not is_launching_rank():
            return
        if plan.checkpoint is None:
            remove_paths(self.folder.by_products)
        remove_temporaries(self.folder.root)
        for text in plan.notes:
            self.note(text)

    def discard_if_not_started(self) -> None:
        """After a failed attempt: if the folder holds no readable checkpoint, remove the attempt's by-products
        (and the folder itself if this run created it and nothing else is there)."""
        ckpt_dir, root = self.folder.checkpoints, Path(self.folder.root)
        if readable_checkpoints(sorted(ckpt_dir.glob("[!.]*.ckpt")) if ckpt_dir.is_dir() else []):
            return
        remove_paths(self.folder.by_products)
        remove_temporaries(root)
        if self.created and root.is_dir() and not any(root.iterdir()):
            root.rmdir()

    # ---------------------------------------------------------------- training
    def trainer(
        self,
        *,
        max_steps: int,
        log_every: int,
        progress: bool,
        callbacks: list,
        extra_callbacks: list = (),
        **options: Any,
    ) -> L.Trainer:
        """The Trainer of this run: the stage's ``callbacks``, its progress bar (:class:`StageBar`), ``extra_callbacks``; CSV
        metrics flushed every ``log_every`` steps (a kill loses little), TensorBoard events, atomic
        checkpoints; ``options``: the stage's other Trainer arguments."""
        for message in UNFOUNDED_WARNINGS:
            warnings.filterwarnings("ignore", message=message)
        root = Path(self.folder.root)
        bars = [StageBar(root.name)] if progress and bars_enabled() else []
        logs, events = self.folder.logs, self.folder.tensorboard
        return L.Trainer(
            default_root_dir=root,
            max_steps=max_steps,
            logger=[
                CSVLogger(logs.parent, name=logs.name, flush_logs_every_n_steps=log_every),
                TensorBoardLogger(events.parent, name=events.name, version=""),
            ],
            log_every_n_steps=log_every,
            callbacks=[*callbacks, *bars, *extra_callbacks],
            enable_progress_bar=False,
            enable_model_summary=False,
            num_sanity_val_steps=0,
            plugins=[AtomicCheckpointIO()],
            **options,
        )

    def fit(self, trainer: L.Trainer, module: L.LightningModule, datamodule: L.LightningDataModule, plan: Resume):
        """Write the identity (launching rank), fit from ``plan.checkpoint``; on failure the folder is left as
        before the attempt unless it holds a checkpoint (:meth:`discard_if_not_started`)."""
        if is_launching_rank():
            write_json(self.folder.resume_identity, self.identity)
        try:
            trainer.fit(module, datamodule=datamodule, ckpt_path=plan.checkpoint)
        except BaseException:
            instead = self.on_failure()
            if is_launching_rank():
                self.discard_if_not_started()
            if instead is not None:
                raise instead from None
            raise
        return trainer
