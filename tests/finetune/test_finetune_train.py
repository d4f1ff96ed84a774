"""Training loop, best-state keeping, predictions, report and figures on synthetic cached neural maps
(labels are a function of the features, so a head can learn them)."""

import json

import numpy as np
import pytest
import torch

from finetune.callbacks import KeepBest
from finetune.config import FinetuneConfig
from finetune.datamodule import CachedTileDataset, SemanticDataModule, dataset_frequencies, select_fraction
from finetune.features import CachedTile
from finetune.head import ClassWeights, HeadConfig, SemanticHead
from finetune.module import SemanticModule
from finetune.prediction import calibrate, load_head, write_predictions
from finetune.report import write_report
from finetune.scoring import build_report, metrics_from_predictions, trivial_row
from finetune.thresholds import ObjectThresholds
from finetune.training import FinetuneLifecycle
from finetune.training import trainer as make_trainer
from helpers.figure_check import FigureSpy, check_report_figures
from snapseg.data.classes import CLASSES, OBJECT_CLASSES
from snapseg.data.outputs import FinetuneRun
from snapseg.geo.tiles import Tile
from snapseg.infra.errors import InputError

pytestmark = pytest.mark.usefixtures("one_thread")

C, R, W = 10, 16, 32


def synthetic_tile(i: int, rng: np.random.Generator) -> CachedTile:
    f = rng.normal(size=(C, R, W)).astype(np.float32)
    surface = f[:5].argmax(0).astype(np.uint8)
    objects = np.stack([f[5 + k] > 0.8 for k in range(5)], -1)
    observed = rng.random((R, W)) > 0.1
    surface[rng.random((R, W)) < 0.1] = 255
    valid = np.ones((R, W), bool)
    valid[:, :2] = False
    f[:, ~valid] = 0
    tile = Tile(100.0 * i, 0.0, 0.0, W * 0.2, R * 0.2, 0.2)
    return CachedTile(f"seg{i}__t0", f"seg{i}", "t0", tile, f.astype(np.float16), valid, surface, objects, observed)


@pytest.fixture(scope="module")
def tiles():
    rng = np.random.default_rng(0)
    return [synthetic_tile(i, rng) for i in range(12)]


def test_select_fraction_deterministic_nested():
    keys = [f"k{i}" for i in range(20)]
    a, b = select_fraction(keys, 0.25), select_fraction(list(reversed(keys)), 0.25)
    assert a == b and len(a) == 5
    assert set(a) <= set(select_fraction(keys, 0.5)) and select_fraction(keys, 1.0) == sorted(keys)
    assert len(select_fraction(keys, 0.01)) == 1
    with pytest.raises(ValueError):
        select_fraction(keys, 0.0)


def test_dataset_items_mask_unscored_cells(tiles):
    ds = CachedTileDataset(tiles)
    it = ds[0]
    t = tiles[0]
    assert it["features"].dtype == torch.float32 and it["features"].shape == (C, R, W)
    scored_s, scored_o = t.scored()
    assert torch.equal(it["surface"] != 255, torch.from_numpy(scored_s))
    assert torch.equal(it["object_mask"], torch.from_numpy(scored_o))
    sf, of = dataset_frequencies(ds)
    assert sf.sum().item() == pytest.approx(1.0) and (of > 0).all()


def test_training_learns_keeps_best_and_reports(tiles, tmp_path, monkeypatch):
    torch.manual_seed(0)
    train, val, test = CachedTileDataset(tiles[:8]), CachedTileDataset(tiles[8:10]), CachedTileDataset(tiles[10:])
    head = SemanticHead(HeadConfig(in_dim=C, hidden=32))
    w = ClassWeights.from_frequencies(*dataset_frequencies(train))
    module = SemanticModule(head, w, lr=1e-2)
    opts = FinetuneConfig(max_steps=200, val_every=50, progress=False)
    keep = KeepBest()
    trainer = make_trainer(FinetuneLifecycle(FinetuneRun(tmp_path)), opts, keep, True)
    trainer.fit(
        module,
        datamodule=SemanticDataModule(train, val, batch_size=2, steps=opts.max_steps, epoch_steps=opts.val_every),
    )
    assert trainer.global_step == 200
    assert [h["step"] for h in keep.history] == [50, 100, 150, 200]
    import csv

    rows = list(
        csv.DictReader((tmp_path / "logs" / "version_0" / "metrics.csv").open())
    )  # the training and validation curves
    assert [int(r["step"]) for r in rows if r.get("val/loss")] == [49, 99, 149, 199]
    assert sum(1 for r in rows if r.get("train/total")) == 4 * (50 // 50)  # every min(50, val_every) steps
    assert list((tmp_path / "tensorboard").glob("events.out.tfevents.*"))
    best = min(keep.history, key=lambda h: h["val_loss"])
    assert keep.best_step == best["step"] and keep.best == best["val_loss"]
    keep.restore(module, trainer)
    module.eval()
    # the restored state really is the best one: its val loss (mean over the val tiles) matches
    with torch.no_grad():
        losses = []
        for i in range(len(val)):
            batch = {k: v.unsqueeze(0) if isinstance(v, torch.Tensor) else [v] for k, v in val[i].items()}
            losses.append(module.step(batch, flip=False)["total"].item())
    assert sum(losses) / len(losses) == pytest.approx(keep.best, rel=1e-4)

    thresholds = calibrate(head, val)
    assert thresholds.calibrated and all(0 < t < 1 for t in thresholds.values)
    metrics = write_predictions(head, test, tmp_path / "predictions", thresholds)
    report = build_report(
        metrics,
        trivial_row(test, 0),
        mode="pretrained",
        data="synthetic",
        mapper="none",
        split="test",
        num_test_tiles=len(test),
        num_train_tiles=8,
        num_labelled_train_tiles=8,
        train_fraction=1.0,
        steps=200,
        best_step=keep.best_step,
        features="features/test",
    )
    assert report["surface"]["mean_recall"] > 0.8
    assert report["object"]["mean_recall"] > 0.6
    # the labels are learnable: far above the trivial constant by AP and calibrated F1
    assert report["mean_ap"] > 2 * report["trivial"]["mean_ap"]
    assert report["calibrated"]["object"]["mean_f1"] > 0.5 > report["trivial"]["calibrated"]["object"]["mean_f1"]

    # prediction files alone reproduce the numbers exactly
    again, n, trivial = metrics_from_predictions(tmp_path / "predictions", thresholds, 0)
    assert n == 2 and again.compute() == {k: report[k] for k in again.compute()}
    assert "objects_within" in again.compute() and report["headline"]["object_f1_1m"] is not None
    assert trivial == {k: v for k, v in report["trivial"].items() if k != "headline"}
    z = np.load(tmp_path / "predictions" / "seg10__t0.npz", allow_pickle=False)
    assert z["surface"].dtype == np.uint8 and z["objects"].dtype == bool and z["objects"].shape == (R, W, 5)
    assert z["surface_probs"].dtype == z["object_probs"].dtype == np.float16
    assert z["object_probs"].shape == z["surface_probs"].shape == (R, W, 5)
    assert (z["surface"][:, :2] == 255).all() and not z["objects"][:, :2].any()
    # the saved objects are the calibrated ones: p >= threshold on the saved float16 probabilities
    want = z["object_probs"].astype(np.float32) >= np.array(thresholds.values, np.float32)
    assert np.array_equal(z["objects"], want & z["map_valid"][..., None])

    # report + figures (the cached test features are found through report["features"])
    for t in test.tiles:
        from snapseg.infra.atomic import save_npz

        save_npz(
            tmp_path / "features" / "test" / f"{t.key}.npz",
            features=t.features,
            valid=t.valid,
            surface=t.surface,
            objects=t.objects,
            observed=t.observed,
            tile=t.tile.to_array(),
            key=np.array(t.key),
            segment=np.array(t.segment),
            tile_id=np.array(t.tile_id),
        )
    import finetune.report as report_mod

    spy = FigureSpy(report_mod.save_figure)
    monkeypatch.setattr(report_mod, "save_figure", spy)
    write_report(tmp_path, report, [{**report, "mode": "random"}, {**report, "mode": "scratch"}], tsne_per_class=8)
    doc = json.loads((tmp_path / "report.json").read_text())
    assert set(doc["classes"]) == set(CLASSES)
    md = (tmp_path / "report.md").read_text()
    assert all(c in md for c in CLASSES) and "| class | pretrained | random | scratch |" in md
    objects = md.split("## Objects within a distance")[1].split("## Run")[0]
    assert "| run | object F1 @ 1 m | object AP @ 1 m |" in objects and "| trivial (constant) |" in objects
    assert "### Within 1 m" in objects and "### Within 0.5 m" in objects
    check_report_figures(tmp_path / "figures", spy.figures, num_tiles=2, num_reports=3, trained=True)


METRIC_KEYS = ("tp", "fp", "fn", "support", "recall", "precision", "iou", "f1", "ap")


def _numbers(m: dict) -> dict:
    """The metric values of a report (or trivial row), without where the thresholds came from."""
    out = {f"{k}.{c}": m["classes"][c].get(k) for c in CLASSES for k in METRIC_KEYS}
    cal = m["calibrated"]
    out |= {f"cal.{k}.{c}": cal["classes"][c][k] for c in CLASSES for k in METRIC_KEYS if k != "ap"}
    for block, d in (("", m), ("cal.", cal)):
        for g in ("", "surface", "object"):
            src = d[g] if g else d
            out |= {f"{block}{g}.{k}": v for k, v in src.items() if k.startswith("mean_")}
    return out


def test_a_last_epoch_shorter_than_the_logging_interval_warns_nothing(tiles, tmp_path):
    """max_steps 51 at val_every 50: the last epoch holds one step, less than the logging interval (50)."""
    import warnings

    train, val = CachedTileDataset(tiles[:4]), CachedTileDataset(tiles[8:10])
    module = SemanticModule(SemanticHead(HeadConfig(in_dim=C, hidden=8)), ClassWeights.uniform(), lr=1e-2)
    opts = FinetuneConfig(max_steps=51, val_every=50, progress=False)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        trainer = make_trainer(FinetuneLifecycle(FinetuneRun(tmp_path)), opts, KeepBest(), True)
        trainer.fit(
            module, datamodule=SemanticDataModule(train, val, batch_size=2, steps=51, epoch_steps=opts.val_every)
        )
    assert trainer.global_step == 51
    assert not [w for w in caught if "smaller than the logging interval" in str(w.message)]


def test_a_constant_head_gets_exactly_the_trivial_row(tiles, tmp_path):
    """A head that outputs constant logits (the train majority surface, every object) and is calibrated on val
    like any head scores exactly the trivial row, whose numbers are the constant's by formula."""
    train, val, test = CachedTileDataset(tiles[:8]), CachedTileDataset(tiles[8:10]), CachedTileDataset(tiles[10:])
    majority = int(dataset_frequencies(train)[0].argmax())
    head = SemanticHead(HeadConfig(in_dim=C, hidden=8))
    with torch.no_grad():
        head.out.weight.zero_()
        head.out.bias.copy_(torch.tensor([0.0] * 5 + [1.5, 2.0, 0.5, 0.3, 2.5]))
        head.out.bias[majority] = 3.0
    thresholds = calibrate(head, val)
    report = build_report(write_predictions(head, test, tmp_path / "p", thresholds), trivial_row(test, majority))
    assert _numbers(report) == _numbers(report["trivial"])
    assert report["headline"] == report["trivial"]["headline"]
    assert report["objects_within"] == report["trivial"]["objects_within"]  # the same instances, scores aside
    # ... and those are the constant's numbers by formula: AP = positive rate, F1 = 2p / (1 + p), recall 1
    scored = [t.scored() for t in test.tiles]
    gt_o = np.concatenate([t.objects[vo] for t, (_, vo) in zip(test.tiles, scored)])
    gt_s = np.concatenate([t.surface[v] for t, (v, _) in zip(test.tiles, scored)])
    for k, name in enumerate(OBJECT_CLASSES):
        p, c = gt_o[:, k].mean(), report["classes"][name]
        assert c["ap"] == pytest.approx(p, rel=1e-6) and c["recall"] == 1.0
        assert report["calibrated"]["classes"][name]["f1"] == pytest.approx(2 * p / (1 + p))
    p = (gt_s == majority).mean()
    assert report["classes"][CLASSES[majority]]["f1"] == pytest.approx(2 * p / (1 + p))


def test_load_head_thresholds_old_and_mismatched(tmp_path, capsys):
    from safetensors.torch import save_file

    from snapseg.infra.atomic import write_json

    head = SemanticHead(HeadConfig(in_dim=C, hidden=8))
    save_file(head.state_dict(), str(tmp_path / "head.safetensors"))
    th = ObjectThresholds((0.2, 0.3, 0.4, 0.6, 0.7))
    doc = {"format": "snapseg.finetune.head", "version": 2, "config": head.config.to_dict()}
    write_json(tmp_path / "head.json", {**doc, "object_thresholds": th.to_dict()})
    loaded, got, _ = load_head(tmp_path)
    assert got == th and not loaded.training
    assert all(torch.equal(a, b) for a, b in zip(loaded.state_dict().values(), head.state_dict().values()))
    write_json(tmp_path / "head.json", {**doc, "version": 1})  # written before calibration
    capsys.readouterr()
    assert load_head(tmp_path)[1] == ObjectThresholds.default()
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no object_thresholds" in err and "0.5" in err
    bad = {**th.to_dict(), "classes": list(reversed(OBJECT_CLASSES))}
    write_json(tmp_path / "head.json", {**doc, "object_thresholds": bad})
    with pytest.raises(InputError, match="head.json: object_thresholds classes"):
        load_head(tmp_path)


def test_data_module_ranks_split_the_one_process_batch():
    """With 2 DDP ranks each takes half of every step's batch of the one-process draw."""
    one = SemanticDataModule(list(range(50)), None, batch_size=4, steps=20, seed=5)
    g = torch.Generator().manual_seed(5)
    assert torch.equal(one.train_order().flatten(), torch.randint(50, (80,), generator=g))
    assert SemanticDataModule(list(range(50)), None, batch_size=3, steps=20, ranks=2).batch_size == 2
    assert SemanticDataModule(list(range(1)), None, batch_size=4, steps=20, ranks=2).batch_size == 2


DDP_SCRIPT = """
import sys, json, torch
sys.path.insert(0, {tests!r})
import numpy as np
from test_finetune_train import synthetic_tile, C
from finetune.callbacks import KeepBest
from finetune.datamodule import CachedTileDataset, SemanticDataModule
from finetune.head import ClassWeights, HeadConfig, SemanticHead
from finetune.module import SemanticModule
from finetune.config import FinetuneConfig
from finetune.training import FinetuneLifecycle, trainer as make_trainer
from snapseg.data.outputs import FinetuneRun
import lightning as L

class Seen(L.Callback):
    def __init__(self): self.keys = []
    def on_train_batch_start(self, trainer, module, batch, i): self.keys += list(batch["key"])

devices = int(sys.argv[1])
rng = np.random.default_rng(0)
tiles = [synthetic_tile(i, rng) for i in range(6)]
torch.manual_seed(0)
module = SemanticModule(SemanticHead(HeadConfig(in_dim=C, hidden=8)), ClassWeights.uniform(), lr=1e-3,
                        flips=False)
opts = FinetuneConfig(max_steps=6, val_every=3, progress=False, accelerator="cpu", devices=devices)
init = {{k: v.tolist() for k, v in module.head.state_dict().items()}}
seen = Seen()
run = FinetuneRun(__import__("pathlib").Path({out!r}) / f"d{{devices}}")
trainer = make_trainer(FinetuneLifecycle(run), opts, KeepBest(), True)
trainer.callbacks.append(seen)
trainer.fit(module, datamodule=SemanticDataModule(CachedTileDataset(tiles[:4]), CachedTileDataset(tiles[4:]),
            batch_size=2, steps=6, epoch_steps=3, ranks=devices))
state = {{k: v.tolist() for k, v in module.head.state_dict().items()}}
json.dump({{"keys": seen.keys, "step": trainer.global_step, "state": state, "init": init}},
          open({out!r} + f"/d{{devices}}-rank{{trainer.global_rank}}.json", "w"))
"""


@pytest.mark.slow
def test_two_ddp_ranks_train_the_head_of_one_process(tmp_path):
    """gloo DDP with 2 processes, each on half of every batch, gives the head a one-process run gives."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    script = tmp_path / "ddp.py"
    script.write_text(DDP_SCRIPT.format(tests=str(Path(__file__).parent), out=str(tmp_path)))
    root = Path(__file__).resolve().parents[2]  # this checkout's packages, not an installed copy's
    path = os.pathsep.join([str(root), str(root / "tests")])
    env = {**os.environ, "PYTHONPATH": path, "OMP_NUM_THREADS": "1", "PL_DISABLE_FORK": "1"}
    for devices in (1, 2):
        res = subprocess.run(
            [sys.executable, str(script), str(devices)],
            cwd=tmp_path,
            env=env,
            capture_output=True,
            text=True,
            timeout=300,
        )
        assert res.returncode == 0, res.stderr[-2000:]
    one, r0, r1 = (json.loads((tmp_path / f).read_text()) for f in ("d1-rank0.json", "d2-rank0.json", "d2-rank1.json"))
    assert one["step"] == r0["step"] == r1["step"] == 6
    # rank 0 saw the first item of every one-process batch, rank 1 the second
    assert r0["keys"] == one["keys"][0::2] and r1["keys"] == one["keys"][1::2]
    flat = lambda st: np.concatenate([np.ravel(st[k]) for k in sorted(st)])  # noqa: E731
    a, b0, b1 = flat(one["state"]), flat(r0["state"]), flat(r1["state"])
    np.testing.assert_array_equal(b0, b1)  # the ranks hold one model
    # ... and it is the one-process model up to the loss normalisation: each rank's loss is a mean over its own
    # valid cells, the one-process loss a mean over the batch's (equal only for equal valid counts)
    moved = np.linalg.norm(a - flat(one["init"]))  # what training changed
    assert moved > 0 and np.linalg.norm(b0 - a) < 0.1 * moved
