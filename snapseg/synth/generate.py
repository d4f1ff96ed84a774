"""Generate a whole synthetic-city dataset: segments in parallel, resumable, index files last."""

from __future__ import annotations

import json
import multiprocessing as mp
import os
from pathlib import Path

import numpy as np

from snapseg.data.classes import SYNTH_EXTRA_IDS
from snapseg.data.dataset import SPLITS, CameraSpec, DatasetReader, DatasetWriter, Query, View
from snapseg.data.outputs import DatasetFolder
from snapseg.infra.atomic import atomic_dir, remove_temporaries
from snapseg.infra.errors import InputError
from snapseg.infra.progress import bar as progress_bar

from .config import SynthConfig
from .presets import get_preset
from .segment import GENERATOR_VERSION, SegmentBuilder, segment_id, split_of


def _segment_done(out: Path, index: int, seed: int, preset: str) -> bool:
    """True if segment ``index`` is complete; InputError if it was made with other settings."""
    path = out / "segments" / segment_id(index) / "segment.json"
    if not path.is_file() or not (path.parent / "queries.json").is_file():
        return False
    try:
        meta = json.loads(path.read_text()).get("meta", {})
    except (OSError, json.JSONDecodeError):
        return False
    made = (meta.get("seed"), meta.get("preset"), meta.get("generator_version"))
    if made != (seed, preset, GENERATOR_VERSION):
        raise InputError(
            path,
            f"segment was made with seed/preset/version {made}, not {(seed, preset, GENERATOR_VERSION)};"
            " use a fresh --out folder",
        )
    return True


def _build(job: tuple[str, int, int, str, int]) -> int:
    out, index, seed, preset, nthreads = job
    folder = Path(out) / "segments" / segment_id(index)
    with atomic_dir(folder) as tmp:
        SegmentBuilder(index, seed, get_preset(preset), tmp, nthreads).build()
    return index


def generate(
    out: str | Path,
    preset: str = "tiny",
    segments: int | None = None,
    seed: int = 0,
    workers: int = 1,
    progress: bool = False,
) -> Path:
    """Generate (or complete) a synthetic-city dataset in ``out`` and return its path.

    ``segments`` defaults to the preset's number. Segments already complete in ``out`` are kept;
    half-written ones (temporary folders of an interrupted run) are removed and redone. The index files
    dataset.json and queries.jsonl are written last.
    """
    spec = get_preset(preset)
    n = spec.segments if segments is None else int(segments)
    if n < 1:
        raise InputError(None, f"--segments must be at least 1, got {n}")
    if workers < 1:
        raise InputError(None, f"--workers must be at least 1, got {workers}")
    out = Path(out)
    seg_root = out / "segments"
    seg_root.mkdir(parents=True, exist_ok=True)
    remove_temporaries(seg_root)
    todo = [i for i in range(n) if not _segment_done(out, i, seed, preset)]
    nthreads = max(1, (os.cpu_count() or 1) // workers)
    jobs = [(str(out), i, seed, preset, nthreads) for i in todo]

    bar = progress_bar(total=n, initial=n - len(todo), desc=f"synth {preset}", unit="segment", enabled=progress)
    if workers == 1 or len(jobs) <= 1:
        for job in jobs:
            _build(job)
            bar.update()
    else:
        with mp.get_context("spawn").Pool(min(workers, len(jobs))) as pool:
            for _ in pool.imap_unordered(_build, jobs):
                bar.update()
    bar.close()
    _write_index(out, n, seed, preset)
    return out


def synthesize(out: str | Path, config: SynthConfig, progress: bool = False) -> DatasetFolder:
    """The synthetic city of ``config`` generated (or completed) in ``out`` (:func:`generate`): the dataset it
    wrote, as its contract."""
    return DatasetFolder(generate(out, config.preset, config.segments, config.seed, config.workers, progress=progress))


def _query_from_json(d: dict) -> Query:
    """A Query record back from the JSON this package wrote (Query.to_dict)."""
    v = dict(d["view"])
    v["camera"] = CameraSpec(**v["camera"])
    v["world_T_cam"] = np.asarray(v["world_T_cam"], np.float64)
    return Query(d["id"], d["segment"], d["tile"], View(**v))


def _write_index(out: Path, n: int, seed: int, preset: str) -> None:
    writer = DatasetWriter(out, name=f"synth-{preset}-seed{seed}")
    splits: dict[str, list[str]] = {s: [] for s in SPLITS}
    queries = []
    for i in range(n):
        sid = segment_id(i)
        splits[split_of(i)].append(sid)
        path = out / "segments" / sid / "queries.json"
        queries += [_query_from_json(d) for d in json.loads(path.read_text())]
    writer.write_queries(queries)
    writer.write_index(
        {s: ids for s, ids in splits.items() if ids},
        {
            "generator": "snapseg.synth",
            "generator_version": GENERATOR_VERSION,
            "preset": preset,
            "seed": seed,
            "synthetic_class_ids": {str(k): v for k, v in SYNTH_EXTRA_IDS.items()},
        },
    )
    DatasetReader(out).validate()
