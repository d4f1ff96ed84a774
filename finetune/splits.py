"""Which dataset split trains, validates and tests a fine-tuning run (docs/finetune.md, Splits).

With the default ``splits`` (train, val, test), a dataset that lacks val or test (a small capture,
docs/import.md) uses what it has: no test -> the val split is scored (it also calibrates the object
thresholds and picks the kept state, so the numbers are optimistic); no val -> the thresholds and the
kept state come from the train tiles (optimistic too). No train split, or neither val nor test, is refused.
Splits named explicitly by ``--splits`` must all exist.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

from snapseg.data.dataset import DatasetReader
from snapseg.infra.errors import InputError

from .config import FinetuneConfig

DEFAULT_SPLITS = ("train", "val", "test")
ROLES = ("train", "val", "test")  # what each of FinetuneConfig.splits does: trains, validates/calibrates, is scored


def tiled_splits(reader: DatasetReader) -> set[str]:
    """The splits of ``reader`` with at least one tile."""
    return {s for s in reader.splits if any(seg.tiles for seg in reader.segments(s))}


def settle_splits(data: Path | DatasetReader, opts: FinetuneConfig) -> tuple[FinetuneConfig, str | None]:
    """(``opts`` with the splits the run uses, the note line saying what stands in for a missing split, or
    None when the splits are used as given) for the dataset at ``data`` (or its reader). InputError
    (dataset.json) when no split can train or be scored, or when a split named by ``--splits`` does not exist."""
    reader = data if isinstance(data, DatasetReader) else DatasetReader(data)
    index = Path(reader.root) / "dataset.json"
    have = tiled_splits(reader)
    splits = tuple(opts.splits)
    if splits != DEFAULT_SPLITS:
        missing = [s for s in dict.fromkeys(splits) if s not in have]
        if missing:
            raise InputError(index, f"--splits {','.join(splits)}: no tiles in split(s) {', '.join(missing)}")
        return opts, None
    train, val, test = splits
    if train not in have:
        raise InputError(index, f"no {train!r} split with tiles: nothing to train on (see docs/import.md, Layout)")
    if val not in have and test not in have:
        raise InputError(
            index, "only a 'train' split: no val or test split to score on (lay out more blocks: docs/import.md)"
        )
    if val in have and test in have:
        return opts, None
    if test not in have:
        used = (train, val, val)
        what = f"no {test!r} split: the {val!r} split is scored and also calibrates the thresholds and picks the kept state"
    else:
        used = (train, train, test)
        what = f"no {val!r} split: the thresholds and the kept state come from the {train!r} tiles"
    note = f"{what} in {reader.root}, so the numbers are optimistic (--splits {','.join(used)})"
    return replace(opts, splits=used), note


def splits_record(opts: FinetuneConfig, note: str | None) -> dict:
    """report.json's ``splits``: the split of each role, and the note when one stood in for another."""
    return {**dict(zip(ROLES, opts.splits)), **({"note": note} if note else {})}
