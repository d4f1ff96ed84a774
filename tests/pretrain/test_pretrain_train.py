"""Pretraining end to end: a few steps lower the loss; the CLI run folder; resume; DDP on 2 CPU processes."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import textwrap
import warnings
from pathlib import Path

import lightning as L
import pytest
import torch
from safetensors.torch import load_file

from helpers.pretrain_scene import DETERMINISTIC_DATA, seeded_per_example, write_dataset
from pretrain.config import PretrainConfig
from pretrain.datamodule import MapDataset
from pretrain.module import PretrainModule
from snapseg.app.cli import main
from snapseg.model import NeuralMapper

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return write_dataset(tmp_path_factory.mktemp("pt") / "ds")


@pytest.mark.slow
@pytest.mark.usefixtures("one_thread")
def test_a_few_steps_lower_the_loss(dataset):
    torch.manual_seed(0)
    cfg = PretrainConfig.preset("tiny", lr=3e-3)
    module = PretrainModule(cfg)
    ds = MapDataset(dataset, "train", cfg, train=False)  # fixed views and heights
    examples = [ds[i] for i in range(2)]
    opt = torch.optim.Adam(module.parameters(), lr=cfg.lr)

    def loss_now() -> float:
        with torch.no_grad():
            g = torch.Generator().manual_seed(0)
            return sum(float(module.objective(module.mapper, ex, train=False, generator=g)[0]) for ex in examples)

    before = loss_now()
    for _ in range(12):
        loss = sum(module.objective(module.mapper, ex, train=True)[0] for ex in examples)
        opt.zero_grad()
        loss.backward()
        opt.step()
    after = loss_now()
    # chance: InfoNCE of uniform scores over the GT + 128 sampled poses, summed over the 2 examples
    chance = 2 * math.log(cfg.val_num_poses + 1)
    assert before > 0.9 * chance  # untrained: about chance (measured 9.08-9.96 against 9.73)
    # measured after 12 steps, torch seeds 0-2, one thread: 9.08 -> 5.66, 9.96 -> 5.59, 9.65 -> 5.32 (two
    # threads: 5.58, 5.63, 5.31; the issue: 9.55 -> 5.34), drops of 3.42-4.37. A drop of 2.0 (58 % of the
    # smallest) is well outside that spread, and 7x the old 0.3; the trained loss must also be well below chance
    assert after < before - 2.0 and after < 0.7 * chance


@pytest.mark.slow
def test_cli_run_folder_and_resume(dataset, tmp_path, capsys):
    run = tmp_path / "run"
    args = [
        "pretrain",
        "--data",
        str(dataset),
        "--out",
        str(run),
        "--preset",
        "tiny",
        "--max-steps",
        "3",
        "--val-every",
        "2",
    ]
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert main(args) == 0
    # one bar (a plain line off a terminal): the steps, the training loss, the last val loss against chance
    bar_lines = [line for line in capsys.readouterr().err.splitlines() if line.startswith("run:")]
    assert bar_lines and "3/3" in bar_lines[-1] and "train/objective" in bar_lines[-1]
    assert "val/loss " in bar_lines[-1] and "(chance " in bar_lines[-1]
    # the tiny dataset's epoch is shorter than the logging interval: metrics are still logged (the header
    # below), without Lightning's warning that they may not be; nor torch's pytree deprecation inside Lightning
    assert not [
        w for w in caught if "smaller than the logging interval" in str(w.message) or "LeafSpec" in str(w.message)
    ]
    for name in (
        "mapper.json",
        "mapper.safetensors",
        "last/mapper.json",
        "pretrain.json",
        "logs/version_0/metrics.csv",
        "checkpoints/last.ckpt",
    ):
        assert (run / name).is_file(), name
    assert list((run / "tensorboard").glob("events.*"))
    header = (run / "logs" / "version_0" / "metrics.csv").read_text().splitlines()[0]
    assert "train/loss" in header and "val/recall_2m_5deg" in header and "train/temperature" in header
    mapper = NeuralMapper.load(run)
    assert mapper.config == PretrainConfig.preset("tiny").mapper
    # a changed model or objective key is refused (and leaves the run folder alone)
    final = load_file(run / "last" / "mapper.safetensors")
    assert main(args + ["--lr", "0.5"]) == 2
    assert "another config" in capsys.readouterr().err
    assert not (run / "logs" / "version_1").exists()
    # the same config resumes from last.ckpt in a new log version (a resume after an interruption is checked
    # against an uninterrupted run below). The run finished at step 3, which is not a validation step
    # (every 2): last.ckpt must still hold step 3, so the rerun trains nothing and leaves the weights alone
    assert torch.load(run / "checkpoints" / "last.ckpt", weights_only=True)["global_step"] == 3
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert main(args) == 0
    # resuming writes into the run's checkpoints/ and continues the data draw: Lightning's warnings that this
    # may be wrong do not hold (the resume test below), and are not shown
    assert not [w for w in caught if "resuming" in str(w.message) or "exists and is not empty" in str(w.message)]
    assert (run / "logs" / "version_1").is_dir()
    assert torch.load(run / "checkpoints" / "last.ckpt", weights_only=True)["global_step"] == 3
    again = load_file(run / "last" / "mapper.safetensors")
    assert all(torch.equal(final[k], again[k]) for k in final)
    # a runtime key may change: more steps extend the run from step 3, and pretrain.json records them
    assert main(args[:-4] + ["--max-steps", "5", "--val-every", "2"]) == 0
    assert "max_steps 3 -> 5" in capsys.readouterr().err
    assert torch.load(run / "checkpoints" / "last.ckpt", weights_only=True)["global_step"] == 5
    assert json.loads((run / "pretrain.json").read_text())["max_steps"] == 5


class _Crash(L.Callback):
    """Interrupts training at the start of step ``at`` (after the checkpoint of step ``at``)."""

    def __init__(self, at: int):
        self.at = at

    def on_train_batch_start(self, trainer, module, batch, batch_idx):
        if trainer.global_step == self.at:
            raise RuntimeError("simulated crash")


class _Steps(L.Callback):
    """The global steps this attempt trained."""

    def __init__(self):
        self.steps: list[int] = []

    def on_train_batch_start(self, trainer, module, batch, batch_idx):
        self.steps.append(trainer.global_step)


@pytest.fixture(scope="module")
def one_map_dataset(tmp_path_factory):
    """One train map (1 segment, 2 queries = queries_per_map) and one val map: an epoch is one step, so
    any step ends an epoch and the data order cannot differ between runs."""
    return write_dataset(tmp_path_factory.mktemp("pt1") / "ds", {"s0": "train", "s2": "val"}, queries_per_segment=2)


@pytest.mark.slow
@pytest.mark.usefixtures("one_thread")  # the same kernels in every run
def test_resume_after_an_interruption_matches_an_uninterrupted_run(one_map_dataset, tmp_path, monkeypatch):
    """A 6-step run interrupted at step 3 and resumed from last.ckpt ends like an uninterrupted 6-step run:
    global step, weights (mapper and temperature), Adam and schedule state (they shape steps 4-6), the best-
    mapper export and its state. Random draws are made a function of (example, step) (pretrain_scene), so
    the two runs are comparable number for number; the resumed attempt must train steps 3-5 only."""
    from pretrain.callbacks import ExportMapper
    from pretrain.objective import PoseObjective
    from pretrain.train import train

    monkeypatch.setattr(PoseObjective, "forward", seeded_per_example(PoseObjective.forward))
    cfg = PretrainConfig.preset("tiny", max_steps=6, val_every_steps=3, **DETERMINISTIC_DATA)
    assert len(MapDataset(one_map_dataset, "train", cfg, train=True)) == 1

    full = train(one_map_dataset, tmp_path / "full", cfg, progress=False).trainer
    assert full.global_step == 6
    with pytest.raises(RuntimeError, match="simulated crash"):
        train(one_map_dataset, tmp_path / "cut", cfg, callbacks=[_Crash(3)], progress=False)
    at3 = torch.load(tmp_path / "cut" / "checkpoints" / "last.ckpt", weights_only=True)
    assert at3["global_step"] == 3
    steps = _Steps()
    resumed = train(one_map_dataset, tmp_path / "cut", cfg, callbacks=[steps], progress=False).trainer
    assert resumed.global_step == 6 and steps.steps == [3, 4, 5]

    a, b = full.lightning_module.state_dict(), resumed.lightning_module.state_dict()
    assert a.keys() == b.keys()
    moved = max(float((a[k] - at3["state_dict"][k]).abs().max()) for k in a)
    diff = max(float((a[k] - b[k]).abs().max()) for k in a)
    # steps 4-6 moved the weights by up to 6.0e-3; the resumed run measured bitwise equal (0.0). The 1e-6
    # tolerance only leaves room for other kernels: resuming with a fresh Adam state measured 1.0e-2 apart,
    # with the schedule restarted at step 0 3.2e-3
    assert moved > 1e-3 and diff < 1e-6, (moved, diff)
    (ea,), (eb,) = ([c for c in t.callbacks if isinstance(c, ExportMapper)] for t in (full, resumed))
    assert ea.best == pytest.approx(eb.best, abs=1e-6)
    best_a, best_b = (
        load_file(tmp_path / "full" / "mapper.safetensors"),
        load_file(tmp_path / "cut" / "mapper.safetensors"),
    )
    assert max(float((best_a[k] - best_b[k]).abs().max()) for k in best_a) < 1e-6
    oa, ob = (json.loads((tmp_path / r / "objective.json").read_text()) for r in ("full", "cut"))
    assert oa["log_temperature"] == pytest.approx(ob["log_temperature"], abs=1e-6)


DDP_SCRIPT = """
import json, sys
from pathlib import Path
import lightning as L
import torch
from pretrain.config import PretrainConfig
from pretrain.objective import PoseObjective
from pretrain.train import train
from helpers.pretrain_scene import DETERMINISTIC_DATA, seeded_per_example

PoseObjective.forward = seeded_per_example(PoseObjective.forward)
data, out, devices, batch = Path(sys.argv[1]), Path(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])

class Record(L.Callback):
    def on_train_start(self, trainer, module):
        self.seen = []
        self.init = {k: v.detach().clone() for k, v in module.state_dict().items()}
    def on_train_batch_start(self, trainer, module, batch, batch_idx):
        self.seen.append([trainer.global_step, [ex.map_id for ex in batch]])
    def on_train_end(self, trainer, module):
        r = trainer.global_rank
        final = {k: v.detach().clone() for k, v in module.state_dict().items()}
        torch.save({"init": self.init, "final": final}, out / f"weights_rank{r}.pt")
        (out / f"seen_rank{r}.json").write_text(json.dumps(self.seen))

cfg = PretrainConfig.preset("tiny", max_steps=2, val_every_steps=100, batch_size=batch, **DETERMINISTIC_DATA)
train(data, out / "run", cfg, devices=devices, strategy="ddp" if devices > 1 else "auto", accelerator="cpu",
      callbacks=[Record()], progress=False)
"""


@pytest.fixture(scope="module")
def two_map_dataset(tmp_path_factory):
    """Two train maps (2 segments x 2 queries = queries_per_map), no val split."""
    return write_dataset(tmp_path_factory.mktemp("pt2") / "ds", {"s0": "train", "s1": "train"}, queries_per_segment=2)


def _run_script(data: Path, out: Path, devices: int, batch: int) -> None:
    out.mkdir()
    script = out / "run.py"
    script.write_text(textwrap.dedent(DDP_SCRIPT))
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), str(ROOT / "tests")]), OMP_NUM_THREADS="1")
    r = subprocess.run(
        [sys.executable, str(script), str(data), str(out), str(devices), str(batch)],
        env=env,
        cwd=out,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr[-3000:]


@pytest.mark.slow
def test_ddp_two_processes_match_one_process_with_twice_the_batch(two_map_dataset, tmp_path):
    """2 gloo processes x batch 1 and 1 process x batch 2, 2 steps on the same 2 maps: the ranks see different
    maps at every step (together: both), and the weights equal the single process's within float rounding
    (DDP averages the two gradients; batch 2 averages the two losses). Random draws are a function of
    (example, step) in both runs (pretrain_scene.seeded_per_example)."""
    _run_script(two_map_dataset, tmp_path / "ddp", devices=2, batch=1)
    _run_script(two_map_dataset, tmp_path / "one", devices=1, batch=2)
    seen0, seen1, seen = (
        json.loads((tmp_path / d / f"seen_rank{r}.json").read_text()) for d, r in (("ddp", 0), ("ddp", 1), ("one", 0))
    )
    maps = {"s0/t0", "s1/t0"}
    assert [s for s, _ in seen0] == [s for s, _ in seen1] == [s for s, _ in seen] == [0, 1]
    for (_, a), (_, b), (_, both) in zip(seen0, seen1, seen):
        assert len(a) == len(b) == 1 and {a[0], b[0]} == maps and set(both) == maps
    w0, w1, w = (
        torch.load(tmp_path / d / f"weights_rank{r}.pt", weights_only=True)
        for d, r in (("ddp", 0), ("ddp", 1), ("one", 0))
    )
    init = w["init"]
    assert all(torch.equal(init[k], w0["init"][k]) for k in init)  # the same seeded initial weights
    moved = max(float((w["final"][k] - init[k]).abs().max()) for k in init)
    diff = max(float((w0["final"][k] - w["final"][k]).abs().max()) for k in init)
    diff_ranks = max(float((w0["final"][k] - w1["final"][k]).abs().max()) for k in init)
    # 2 Adam steps moved the weights by up to 6.0e-3; DDP vs one process measured 6e-8 apart (float summation
    # order). Over 3 steps those rounding differences flipped a discrete RANSAC draw (1.4e-4 apart, 1.6 % of
    # the movement), hence 2 steps and a 1e-6 tolerance
    assert moved > 1e-3 and diff < 1e-6 and diff_ranks == 0.0, (moved, diff, diff_ranks)
    assert (tmp_path / "ddp" / "run" / "mapper.safetensors").is_file()


@pytest.mark.usefixtures("one_thread")
def test_no_val_split_trains_and_says_so(tmp_path, capsys):
    """A small capture's dataset may have no val split: pretraining runs, checkpoints at --val-every, keeps the
    final mapper and says so in one line."""
    data = write_dataset(tmp_path / "ds", {"seg0": "train"}, queries_per_segment=2)
    run = tmp_path / "run"
    args = ["pretrain", "--data", str(data), "--out", str(run), "--preset", "tiny", "--max-steps", "2"]
    assert main([*args, "--val-every", "1"]) == 0
    notes = [line for line in capsys.readouterr().err.splitlines() if "no validation loss" in line]
    assert notes == [
        f"note: no query of a 'val'-split segment in {data}: no validation loss; checkpoints every 1 steps and "
        "the final mapper is kept"
    ]
    final, kept = load_file(run / "last" / "mapper.safetensors"), load_file(run / "mapper.safetensors")
    assert all(torch.equal(final[k], kept[k]) for k in final)
    assert "val/loss" not in (run / "logs" / "version_0" / "metrics.csv").read_text().splitlines()[0]
