"""Fault tests with real processes and signals: kill -9 mid-run and rerun, a full disk (file-size limit),
two processes on one output folder. Each rerun must finish with what an uninterrupted run gives."""

from __future__ import annotations

import io
import json
import shutil
import subprocess
import sys
import time
import warnings
from pathlib import Path

import lightning as L
import numpy as np
import pytest
import torch

from helpers.fault_run import kill_when, run_with_file_size_limit, start
from helpers.pretrain_scene import write_dataset
from snapseg.app.cli import main

pytestmark = pytest.mark.slow


def _files(root: Path) -> dict[str, Path]:
    return {str(p.relative_to(root)): p for p in sorted(root.rglob("*")) if p.is_file()}


def assert_same_outputs(a: Path, b: Path, skip: tuple[str, ...] = ()) -> None:
    """Same file names; JSON/PNG/text byte for byte, NPZ array for array (zip entries carry write times)."""
    fa, fb = ({k: v for k, v in _files(r).items() if not k.startswith(skip)} for r in (a, b))
    assert fa.keys() == fb.keys()
    for name, pa in fa.items():
        if pa.suffix == ".npz":
            with np.load(pa) as za, np.load(fb[name]) as zb:
                assert za.files == zb.files, name
                for k in za.files:
                    assert np.array_equal(za[k], zb[k], equal_nan=za[k].dtype.kind in "fc"), (name, k)
        else:
            assert pa.read_bytes() == fb[name].read_bytes(), name


# --- pretraining -------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def one_map(tmp_path_factory):
    """One train map (an epoch is one step, so data order cannot differ between runs) and one val map."""
    return write_dataset(tmp_path_factory.mktemp("faults") / "ds", {"s0": "train", "s2": "val"}, queries_per_segment=2)


def _pretrain_args(data: Path, out: Path, steps: int = 6) -> list[str]:
    return [
        "pretrain",
        "--data",
        str(data),
        "--out",
        str(out),
        "--preset",
        "tiny",
        "--max-steps",
        str(steps),
        "--val-every",
        "2",
    ]


def _step(ckpt: Path) -> int:
    return int(torch.load(ckpt, weights_only=True)["global_step"])


SLOW_STEPS = [("pretrain.module", "PretrainModule.training_step", 0.4)]


class _Steps(L.Callback):
    """The global steps an attempt trained."""

    def __init__(self):
        self.steps: list[int] = []

    def on_train_batch_start(self, trainer, module, batch, batch_idx):
        self.steps.append(trainer.global_step)


@pytest.mark.usefixtures("one_thread")
def test_kill_9_during_pretraining_resumes_from_the_checkpoint(one_map, tmp_path, capsys):
    """SIGKILL once the first checkpoint (step 2) is on disk; rerunning resumes from it (its weights,
    optimizer and RNG states are in it), trains steps 2-5 only and ends with the step count and config of
    an uninterrupted run. The rerun is the command's own function, `pretrain.train.train`, with a step probe."""
    from pretrain.cli import settings
    from pretrain.train import train
    from snapseg.app.cli import build_parser

    full, cut = tmp_path / "full", tmp_path / "cut"
    assert main(_pretrain_args(one_map, full)) == 0
    last = cut / "checkpoints" / "last.ckpt"
    kill_when(_pretrain_args(one_map, cut), lambda: last.is_file(), SLOW_STEPS)
    killed_at = torch.load(last, weights_only=True)
    assert killed_at["global_step"] == 2
    assert {"optimizer_states", "lr_schedulers", "rng_states"} <= set(killed_at)
    capsys.readouterr()
    probe = _Steps()
    config = settings(build_parser("pretrain").parse_args(_pretrain_args(one_map, cut)))
    train(one_map, cut, config, callbacks=[probe], progress=False)
    assert "held no checkpoint" not in capsys.readouterr().err
    assert probe.steps == [2, 3, 4, 5]
    assert _step(last) == _step(full / "checkpoints" / "last.ckpt") == 6
    assert (cut / "pretrain.json").read_bytes() == (full / "pretrain.json").read_bytes()
    assert (cut / "logs" / "version_1" / "metrics.csv").is_file()  # the resumed attempt logs in a new version
    assert not list(cut.rglob(".*.tmp*"))


def test_kill_9_before_the_first_checkpoint_leaves_a_folder_that_starts_afresh(one_map, tmp_path, capsys):
    out = tmp_path / "early"
    kill_when(_pretrain_args(one_map, out), lambda: (out / "pretrain.json").is_file(), SLOW_STEPS)
    assert not (out / "checkpoints" / "last.ckpt").exists()
    capsys.readouterr()
    assert main(_pretrain_args(one_map, out, steps=2)) == 0
    assert "held no checkpoint" in capsys.readouterr().err
    assert _step(out / "checkpoints" / "last.ckpt") == 2
    assert sorted(p.name for p in (out / "logs").iterdir()) == ["version_0"]  # the dead attempt's log is gone


def test_a_full_disk_fails_the_checkpoint_write_cleanly_and_keeps_the_previous_one(one_map, tmp_path):
    """A run at step 2 is extended under a file-size limit above the mapper export and below a checkpoint:
    the checkpoint write fails with one line naming it (exit 1), the step-2 checkpoint still loads, no
    temporary is left, and a rerun without the limit finishes."""
    out = tmp_path / "run"
    assert main(_pretrain_args(one_map, out, steps=2)) == 0
    last = out / "checkpoints" / "last.ckpt"
    before = last.read_bytes()
    limit = ((out / "mapper.safetensors").stat().st_size + len(before)) // 2
    assert (out / "mapper.safetensors").stat().st_size < limit < len(before)
    res = run_with_file_size_limit(_pretrain_args(one_map, out, steps=4), limit)
    lines = res.stderr.strip().splitlines()
    assert res.returncode == 1, res.stderr[-3000:]
    assert lines[-1].startswith("snapseg pretrain: error: ") and "could not be written: File too large" in lines[-1]
    assert "checkpoints" in lines[-1] and "Traceback" not in res.stderr
    assert last.read_bytes() == before and _step(last) == 2
    assert not list(out.rglob(".*.tmp*"))
    assert main(_pretrain_args(one_map, out, steps=4)) == 0
    assert _step(last) == 4


def test_a_second_process_on_the_same_out_is_refused_and_a_stale_lock_is_taken_over(one_map, tmp_path, capsys):
    out = tmp_path / "run"
    first = start(_pretrain_args(one_map, out, steps=40), SLOW_STEPS)
    try:
        lock = out.parent / ".run.lock"
        deadline = time.monotonic() + 120
        while not (lock.is_file() and lock.read_text()):
            assert first.poll() is None and time.monotonic() < deadline
            time.sleep(0.02)
        capsys.readouterr()
        assert main(_pretrain_args(one_map, out, steps=40)) == 1
        err = capsys.readouterr().err.strip()
        assert err.count("\n") == 0 and f"pid {first.pid}" in err and "in use" in err and str(out) in err
    finally:
        first.kill()
        first.communicate()
    assert lock.is_file()  # left behind by the killed process: stale
    assert main(_pretrain_args(one_map, out, steps=2)) == 0
    assert not lock.exists()


# --- synth, rasterize, finetune ----------------------------------------------------------------------
SYNTH = ["--preset", "tiny", "--segments", "3", "--seed", "0"]


@pytest.fixture(scope="module")
def city(tmp_path_factory):
    """The uninterrupted reference: a tiny 3-segment city with its rasters, and a saved tiny mapper."""
    from snapseg.model import MapperConfig, NeuralMapper

    root = tmp_path_factory.mktemp("city")
    assert main(["synth", "--out", str(root / "city"), *SYNTH]) == 0
    assert main(["rasterize", "--data", str(root / "city")]) == 0
    torch.manual_seed(123)
    NeuralMapper(MapperConfig.preset("tiny")).save(root / "mapper")
    return root / "city", root / "mapper"


def test_kill_9_during_synth_then_rerun_gives_the_uninterrupted_files(city, tmp_path):
    """Killed while segment 2 of 3 sits half-written in its temporary folder: the rerun removes it, keeps
    segment 1 and writes the same bytes as an uninterrupted run."""
    ref, _ = city
    out = tmp_path / "city"
    segs = out / "segments"
    kill_when(
        ["synth", "--out", str(out), *SYNTH],
        lambda: (segs / "s0000" / "segment.json").is_file() and any(segs.glob(".s0001*")),
        [("snapseg.synth.segment", "SegmentBuilder.build", 1.0)],
    )
    assert not (out / "dataset.json").exists() and not (segs / "s0001").exists()
    assert main(["synth", "--out", str(out), *SYNTH]) == 0
    assert_same_outputs(ref, out, skip=("rasters",))


def test_kill_9_during_rasterize_then_rerun_gives_the_uninterrupted_rasters(city, tmp_path):
    ref, _ = city
    data = tmp_path / "city"
    shutil.copytree(ref, data, ignore=shutil.ignore_patterns("rasters"))
    rasters = data / "rasters"
    kill_when(
        ["rasterize", "--data", str(data)],
        lambda: any(rasters.glob("*/[!.]*.npz")),
        [("rasterize.dataset_mode", "bin_points", 1.0)],
    )
    done = sorted(rasters.rglob("*.npz"))
    assert 1 <= len(done) < len(list((ref / "rasters").rglob("*.npz")))
    assert main(["rasterize", "--data", str(data)]) == 0
    assert_same_outputs(ref / "rasters", rasters)


FINETUNE = ["--max-steps", "6", "--val-every", "3", "--batch-size", "2", "--hidden", "8", "--quiet"]


@pytest.mark.usefixtures("one_thread")
def test_kill_9_during_finetune_then_rerun_gives_the_uninterrupted_run(city, tmp_path):
    """Killed during head training, after the checkpoint of its first validation (step 3 of 6): the rerun
    reuses the cached maps, resumes from that checkpoint (head, Adam, flip generator, best state, data
    order) and writes the same report, head and predictions as an uninterrupted run, byte for byte."""
    data, mapper = city
    args = lambda out: ["finetune", "--data", str(data), "--mapper", str(mapper), "--out", str(out), *FINETUNE]  # noqa: E731
    assert main(args(tmp_path / "full")) == 0
    cut = tmp_path / "cut"
    last = cut / "checkpoints" / "last.ckpt"
    kill_when(args(cut), last.is_file, [("finetune.module", "SemanticModule.training_step", 0.5)])
    assert not (cut / "report.json").exists() and _step(last) == 3
    cached = {p: p.stat().st_mtime_ns for p in (cut / "features").rglob("[!.]*.npz")}
    assert len(cached) == 4  # the train and val tiles (2 each); the test tiles are cached after training
    assert main(args(cut)) == 0
    assert all(p.stat().st_mtime_ns == t for p, t in cached.items())  # complete cache entries were kept
    head = json.loads((cut / "head.json").read_text())
    assert head["steps"] == 6 and [h["step"] for h in head["val_history"]] == [3, 6]
    assert_same_outputs(tmp_path / "full", cut, skip=("checkpoints", "logs", "tensorboard"))
    resumed = (cut / "logs" / "version_1" / "metrics.csv").read_text()  # the resumed attempt's curves
    assert "val/loss" in resumed.splitlines()[0] and (cut / "logs" / "version_0" / "metrics.csv").is_file()
    assert _step(last) == _step(tmp_path / "full" / "checkpoints" / "last.ckpt") == 6


@pytest.mark.usefixtures("one_thread")
def test_a_damaged_feature_cache_entry_is_detected_and_rebuilt(city, tmp_path):
    """Three damaged cache entries (truncated, a flipped byte, an array rewritten under its old digests)
    are each rebuilt by the rerun, which then reports what the first run reported."""
    data, mapper = city
    out = tmp_path / "run"
    args = ["finetune", "--data", str(data), "--mapper", str(mapper), "--out", str(out), *FINETUNE]
    assert main(args) == 0
    report = (out / "report.json").read_bytes()
    entries = sorted((out / "features").rglob("[!.]*.npz"))
    originals = {p: p.read_bytes() for p in entries[:3]}
    truncated, flipped, edited = entries[:3]
    truncated.write_bytes(originals[truncated][: len(originals[truncated]) // 2])
    raw = bytearray(originals[flipped])
    raw[len(raw) // 2] ^= 0xFF
    flipped.write_bytes(bytes(raw))
    with np.load(edited) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["features"] = arrays["features"] + np.float16(1)  # digests left as they were
    np.savez_compressed(edited, **arrays)
    untouched = {p: p.stat().st_mtime_ns for p in entries[3:]}
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert main(args) == 0
    # the rerun of a finished run trains nothing: no warning that its (empty) loaders are empty
    assert not [w for w in caught if "across ranks is zero" in str(w.message)]
    for p, before in originals.items():
        with np.load(p) as z, np.load(io.BytesIO(before)) as zb:
            assert all(np.array_equal(z[k], zb[k]) for k in zb.files), p
    assert all(p.stat().st_mtime_ns == t for p, t in untouched.items())
    assert (out / "report.json").read_bytes() == report


# --- DDP ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("segment", ["s0", "s1"])  # the ranks see one map each: one case per rank
def test_a_bad_image_met_by_one_ddp_rank_ends_the_run_with_its_one_line(tmp_path, segment):
    """2 gloo processes, each loading one of the 2 train maps: a truncated query image of one map fails
    the rank that loads it; the run (both ranks) ends with exit 2 and that rank's one line, naming the
    image, on stderr; no traceback from either rank and nothing left in --out."""
    from helpers.fault_run import ROOT, _env

    data = write_dataset(tmp_path / "ds", {"s0": "train", "s1": "train"}, queries_per_segment=2)
    bad = data / "segments" / segment / "q0.png"
    bad.write_bytes(bad.read_bytes()[:200])
    out = tmp_path / "run"
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "snapseg",
            *_pretrain_args(data, out, steps=2),
            "--devices",
            "2",
            "--strategy",
            "ddp",
            "--accelerator",
            "cpu",
        ],
        cwd=ROOT,
        env=_env(),
        capture_output=True,
        text=True,
        timeout=300,
    )
    lines = res.stderr.strip().splitlines()
    errors = [ln for ln in lines if "error" in ln.lower()]
    assert res.returncode == 2, res.stderr[-3000:]
    # stderr may also hold torch's C++ DDP notice on unused-parameter search (a warning of rank 0's step)
    assert len(errors) == 1 and errors[0] == lines[-1] and "Traceback" not in res.stderr, res.stderr[-3000:]
    assert lines[-1].startswith("snapseg pretrain: error: ") and str(bad) in lines[-1] and "truncated PNG" in lines[-1]
    assert not out.exists()
