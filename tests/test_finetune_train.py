"""Training loop, best-state keeping, predictions, report and figures on synthetic cached neural maps
(labels are a function of the features, so a head can learn them)."""

import json

import numpy as np
import pytest
import torch
from figure_check import FigureSpy, check_report_figures

from finetune.callbacks import KeepBest
from finetune.data import CachedTileDataset, SemanticDataModule, dataset_frequencies, select_fraction
from finetune.features import CachedTile
from finetune.head import ClassWeights, HeadConfig, SemanticHead
from finetune.module import SemanticModule
from finetune.pipeline import FinetuneOptions, _trainer, build_report, metrics_from_predictions, write_predictions
from finetune.report import write_report
from snapseg.classes import CLASSES
from snapseg.tiles import Tile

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
    opts = FinetuneOptions(max_steps=200, val_every=50, progress=False)
    keep = KeepBest()
    trainer = _trainer(opts, keep, True, tmp_path / "checkpoints")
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

    metrics = write_predictions(head, test, tmp_path / "predictions")
    report = build_report(
        metrics,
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

    # prediction files alone reproduce the numbers exactly
    again, n = metrics_from_predictions(tmp_path / "predictions")
    assert n == 2 and again.compute() == {k: report[k] for k in again.compute()}
    z = np.load(tmp_path / "predictions" / "seg10__t0.npz", allow_pickle=False)
    assert z["surface"].dtype == np.uint8 and z["objects"].dtype == bool and z["objects"].shape == (R, W, 5)
    assert (z["surface"][:, :2] == 255).all() and not z["objects"][:, :2].any()

    # report + figures (the cached test features are found through report["features"])
    for t in test.tiles:
        from snapseg.atomic import save_npz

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
    check_report_figures(tmp_path / "figures", spy.figures, num_tiles=2, num_reports=3, trained=True)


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
from finetune.data import CachedTileDataset, SemanticDataModule
from finetune.head import ClassWeights, HeadConfig, SemanticHead
from finetune.module import SemanticModule
from finetune.pipeline import FinetuneOptions, _trainer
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
opts = FinetuneOptions(max_steps=6, val_every=3, progress=False, accelerator="cpu", devices=devices)
init = {{k: v.tolist() for k, v in module.head.state_dict().items()}}
seen = Seen()
trainer = _trainer(opts, KeepBest(), True, __import__("pathlib").Path({out!r}) / f"d{{devices}}" / "checkpoints")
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
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PL_DISABLE_FORK": "1"}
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
