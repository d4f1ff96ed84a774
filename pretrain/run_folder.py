"""The pretraining run folder's state: fresh, resumable or refused, decided before anything is written.

A run folder counts as *started* only once it holds a readable checkpoint. A folder that failed before its
first checkpoint (a crash or kill -9 during start-up or the first steps) holds only by-products of that
attempt (pretrain.json, logs, tensorboard events, maybe a mapper export): they are removed and the run starts
afresh, whatever config it had. A started folder resumes from ``checkpoints/last.ckpt`` if its model and
objective config equal the new one; the runtime keys (:data:`RUNTIME_KEYS`) may change on resume.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from pathlib import Path

from snapseg.infra.atomic import read_json, remove_temporaries
from snapseg.infra.checkpoints import read_checkpoint
from snapseg.infra.errors import InputError

# settings that shape how long and how observably a run trains, not what it learns per step
RUNTIME_KEYS = frozenset({"max_steps", "num_workers", "val_every_steps", "log_every_steps"})
# what an attempt writes into RUN/ (docs/pretrain.md); removed when the folder turns out not started
BY_PRODUCTS = (
    "pretrain.json",
    "logs",
    "tensorboard",
    "checkpoints",
    "last",
    "mapper.json",
    "mapper.safetensors",
    "objective.json",
)


@dataclass
class Resume:
    """What to do with a run folder: ``checkpoint`` to resume from (None: start afresh) and notes for the
    user (cleaned leftovers, changed runtime keys, a fallback checkpoint)."""

    checkpoint: Path | None
    notes: list[str]


def _readable(paths: list[Path]) -> list[tuple[int, Path]]:
    """(global step, path) of the readable checkpoints among ``paths``, newest step first."""
    out = []
    for p in paths:
        try:
            out.append((int(read_checkpoint(p)["global_step"]), p))
        except InputError:
            pass
    return sorted(out, key=lambda sp: (-sp[0], sp[1].name != "last.ckpt"))


def config_diff(old: dict, new: dict) -> list[str]:
    """Dotted keys whose values differ (mapper keys as ``mapper.<key>``)."""
    keys = []
    for k in sorted(set(old) | set(new)):
        a, b = old.get(k), new.get(k)
        if isinstance(a, dict) and isinstance(b, dict):
            keys += [f"{k}.{sub}" for sub in config_diff(a, b)]
        elif a != b:
            keys.append(k)
    return keys


def plan_resume(out: Path, config, fallback: bool = False) -> Resume:
    """Decide how ``out`` is (re)used with ``config``; InputError (nothing changed) when it cannot be.

    - not started (no readable checkpoint; ``last.ckpt`` unreadable and no fallback asked for is an error
      instead): leftovers removed, start afresh;
    - started with another model/objective config: refused, the differing keys named;
    - started: resume from ``last.ckpt``, or with ``fallback`` from the newest readable checkpoint when
      ``last.ckpt`` is unreadable.
    """
    out = Path(out)
    ckpt_dir = out / "checkpoints"
    last = ckpt_dir / "last.ckpt"
    others = (
        sorted(p for p in ckpt_dir.glob("*.ckpt") if not p.name.startswith(".") and p != last)
        if ckpt_dir.is_dir()
        else []
    )
    notes: list[str] = []
    resume_from: Path | None = None
    if last.is_file():
        try:
            read_checkpoint(last)
            resume_from = last
        except InputError as e:
            good = _readable(others)
            if not fallback:
                alt = f"resume from {good[0][1]} (step {good[0][0]})" if good else "start afresh"
                raise InputError(last, f"{e.problem}; rerun with --fallback-checkpoint to {alt}") from None
            resume_from = good[0][1] if good else None
            notes.append(
                f"{last} is unreadable: "
                + (
                    f"resuming from {resume_from} (step {good[0][0]})"
                    if good
                    else "no other readable checkpoint, starting afresh"
                )
            )
    elif others:
        good = _readable(others)
        resume_from = good[0][1] if good else None
    if resume_from is None:
        left = [n for n in BY_PRODUCTS if (out / n).exists()]
        if left:
            notes.append(f"{out} held no checkpoint (an attempt that stopped before its first one): removed {left}")
        return Resume(None, notes)

    saved = out / "pretrain.json"
    if not saved.exists():
        raise InputError(saved, "missing beside the run's checkpoints; use a new --out")
    old = read_json(saved)
    diff = config_diff(old, json.loads(config.to_json()))
    refused = [k for k in diff if k not in RUNTIME_KEYS]
    if refused:
        raise InputError(
            saved,
            f"the run folder was made with another config (differs in {refused}); "
            "use a new --out or the same model and objective options",
        )
    if diff:
        notes.append(
            f"resuming with changed runtime settings: {', '.join(f'{k} {old.get(k)} -> {getattr(config, k)}' for k in diff)}"
        )
    return Resume(resume_from, notes)


def prepare(out: Path, resume: Resume) -> None:
    """Apply a plan (call it while holding the folder's lock): clear a not-started folder's by-products and
    the temporaries of killed writers."""
    out = Path(out)
    if resume.checkpoint is None:
        for name in BY_PRODUCTS:
            p = out / name
            shutil.rmtree(p) if p.is_dir() else p.unlink(missing_ok=True)
    remove_temporaries(out)


def discard_if_not_started(out: Path, created: bool) -> None:
    """After a failed attempt: if ``out`` holds no readable checkpoint, remove the attempt's by-products (and
    ``out`` itself if this attempt ``created`` it and nothing else is there), so that a failure before the
    first checkpoint leaves no partial output."""
    out = Path(out)
    ckpts = sorted((out / "checkpoints").glob("[!.]*.ckpt")) if (out / "checkpoints").is_dir() else []
    if _readable(ckpts):
        return
    prepare(out, Resume(None, []))
    if created and out.is_dir() and not any(out.iterdir()):
        out.rmdir()
