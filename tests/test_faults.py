"""Fault tests with real processes and signals: kill -9 mid-run and rerun, a full disk (file-size limit),
two processes on one output folder. Each rerun must finish with what an uninterrupted run gives."""

from __future__ import annotations

import time
from pathlib import Path

import lightning as L
import numpy as np
import pytest
import torch

from fault_run import kill_when, run_with_file_size_limit, start
from pretrain_scene import write_dataset
from snapseg.cli import main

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
                    assert np.array_equal(za[k], zb[k]), (name, k)
        else:
            assert pa.read_bytes() == fb[name].read_bytes(), name


# --- pretraining -------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def one_map(tmp_path_factory):
    """One train map (an epoch is one step, so data order cannot differ between runs) and one val map."""
    return write_dataset(tmp_path_factory.mktemp("faults") / "ds", {"s0": "train", "s2": "val"}, queries_per_segment=2)


def _pretrain_args(data: Path, out: Path, steps: int = 6) -> list[str]:
    return ["pretrain", "--data", str(data), "--out", str(out), "--preset", "tiny", "--max-steps", str(steps),
            "--val-every", "2"]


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
    an uninterrupted run. The rerun is the command's own function, `pretrain.cli.train`, with a step probe."""
    from pretrain.cli import config_from_args, train
    from snapseg.cli import build_parser

    full, cut = tmp_path / "full", tmp_path / "cut"
    assert main(_pretrain_args(one_map, full)) == 0
    last = cut / "checkpoints" / "last.ckpt"
    kill_when(_pretrain_args(one_map, cut), lambda: last.is_file(), SLOW_STEPS)
    killed_at = torch.load(last, weights_only=True)
    assert killed_at["global_step"] == 2
    assert {"optimizer_states", "lr_schedulers", "rng_states"} <= set(killed_at)
    capsys.readouterr()
    probe = _Steps()
    config = config_from_args(build_parser("pretrain").parse_args(_pretrain_args(one_map, cut)))
    train(one_map, cut, config, callbacks=[probe], progress=False)
    assert "held no checkpoint" not in capsys.readouterr().out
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
    assert "held no checkpoint" in capsys.readouterr().out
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
