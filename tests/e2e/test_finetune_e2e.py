"""End to end on the tiny synthetic city: every output is written, the mapper stays frozen, the numbers
in report.json (the objects found within a distance included) are reproduced exactly from predictions/*.npz
alone, inputs are checked."""

import json
import shutil

import numpy as np
import pytest
import torch

from helpers.figure_check import FigureSpy, check_report_figures
from helpers.semantic_check import recompute
from snapseg.app.cli import main
from snapseg.data.classes import CLASSES, NO_SURFACE, NUM_SURFACE

pytestmark = [pytest.mark.slow, pytest.mark.usefixtures("one_thread")]

FAST = ["--max-steps", "4", "--val-every", "2", "--batch-size", "2", "--hidden", "8", "--quiet"]


@pytest.fixture(scope="module")
def city(tmp_path_factory):
    """3 tiny segments (train, val, test; 2 tiles each) with LiDAR rasters, and a saved tiny mapper."""
    from rasterize.dataset_mode import rasterize_dataset
    from snapseg.model import MapperConfig, NeuralMapper
    from snapseg.synth import generate

    root = tmp_path_factory.mktemp("ft")
    data = generate(root / "city", preset="tiny", segments=3, seed=0)
    rasterize_dataset(data, progress=False)
    torch.manual_seed(123)  # not the fine-tuning seed, so a fresh mapper differs from this one
    NeuralMapper(MapperConfig.preset("tiny")).save(root / "mapper")
    return data, root / "mapper"


@pytest.fixture
def loaded_mapper(monkeypatch):
    """Records the mapper finetune loads ("mapper") and its digest at load time ("digest")."""
    import finetune.pipeline as pipeline
    from snapseg.infra.digests import module_digest

    seen = {}
    load = pipeline.load_mapper

    def spy(*a, **kw):
        seen["mapper"] = m = load(*a, **kw)
        seen["digest"] = module_digest(m)
        return m

    monkeypatch.setattr(pipeline, "load_mapper", spy)
    return seen


def test_random_init_control_has_the_run_config_fresh_weights_and_stays_frozen(city, tmp_path, loaded_mapper):
    from snapseg.infra.digests import module_digest
    from snapseg.model import NeuralMapper

    data, mapper_dir = city
    seen = loaded_mapper
    out = tmp_path / "random"
    assert (
        main(
            [
                "finetune",
                "--data",
                str(data),
                "--mapper",
                str(mapper_dir),
                "--out",
                str(out),
                "--random-init",
                "--init-seed",
                "5",
                *FAST,
            ]
        )
        == 0
    )
    trained = NeuralMapper.load(mapper_dir)
    m = seen["mapper"]
    assert m.config == trained.config
    assert seen["digest"] != module_digest(trained)
    assert seen["digest"] == module_digest(NeuralMapper.fresh(trained.config, 5))
    assert module_digest(m) == seen["digest"]  # frozen: unchanged by training
    assert all(p.grad is None and not p.requires_grad for p in m.parameters())
    report = json.loads((out / "report.json").read_text())
    assert (report["mode"], report["mapper_weights"], report["mapper_digest"]) == (
        "random",
        "fresh (seed 5)",
        seen["digest"],
    )
    z = np.load(out / "features" / "test" / "s0002__left.npz", allow_pickle=False)
    assert str(z["mapper_digest"]).startswith(seen["digest"])
    head = json.loads((out / "head.json").read_text())
    assert head["steps"] == 4


def test_pretrained_run_writes_everything_and_stays_frozen(city, tmp_path, loaded_mapper, monkeypatch, capsys):
    from snapseg.infra.digests import module_digest
    from snapseg.model import NeuralMapper

    data, mapper_dir = city
    seen = loaded_mapper
    import finetune.report as report_mod

    figs = FigureSpy(report_mod.save_figure)
    monkeypatch.setattr(report_mod, "save_figure", figs)
    weights_before = (mapper_dir / "mapper.safetensors").read_bytes()
    out = tmp_path / "run"
    assert main(["finetune", "--data", str(data), "--mapper", str(mapper_dir), "--out", str(out), *FAST]) == 0

    m = seen["mapper"]
    assert module_digest(m) == seen["digest"] == module_digest(NeuralMapper.load(mapper_dir))
    assert all(p.grad is None and not p.requires_grad for p in m.parameters())
    assert (mapper_dir / "mapper.safetensors").read_bytes() == weights_before

    for f in ("report.json", "report.md", "head.safetensors", "head.json"):
        assert (out / f).is_file(), f
    # 2 test tiles, this run only; 4 head steps need not teach the head more than one class
    check_report_figures(out / "figures", figs.figures, num_tiles=2, num_reports=1, trained=False)
    for split, seg in (("train", "s0000"), ("val", "s0001"), ("test", "s0002")):
        for tile in ("left", "right"):
            z = np.load(out / "features" / split / f"{seg}__{tile}.npz", allow_pickle=False)
            assert z["features"].dtype == np.float16 and z["features"].shape[0] == m.config.feature_dim
    preds = sorted((out / "predictions").glob("*.npz"))
    assert [p.stem for p in preds] == ["s0002__left", "s0002__right"]
    z = np.load(preds[0], allow_pickle=False)
    assert z["surface"].dtype == np.uint8 and z["objects"].dtype == bool and z["object_probs"].dtype == np.float16
    assert z["objects"].shape == z["gt_objects"].shape == z["surface"].shape + (5,)
    assert set(np.unique(z["surface"])) <= set(range(NUM_SURFACE)) | {NO_SURFACE}

    report = json.loads((out / "report.json").read_text())
    assert set(report["classes"]) == set(CLASSES) and report["mode"] == "pretrained"
    # every reported number, recomputed from the predictions alone
    again = recompute(out / "predictions")
    for name in CLASSES:
        assert {k: report["classes"][name][k] for k in again[name]} == again[name], name
    with_support = [again[n]["recall"] for n in CLASSES if again[n]["support"] > 0]
    assert report["mean_recall"] == sum(with_support) / len(with_support)
    ious = [again[n]["iou"] for n in CLASSES if again[n]["support"] > 0]
    assert report["mean_iou"] == sum(ious) / len(ious)
    cal = recompute(out / "predictions", calibrated=True)
    for name in CLASSES:
        assert {k: report["calibrated"]["classes"][name][k] for k in cal[name]} == cal[name], name
    f1 = [cal[n]["f1"] for n in CLASSES if cal[n]["support"] > 0]
    assert report["calibrated"]["mean_f1"] == sum(f1) / len(f1) == report["headline"]["calibrated_mean_f1"]
    assert report["trivial"]["majority_surface"] in CLASSES and report["trivial"]["headline"]["mean_ap"] > 0
    md = (out / "report.md").read_text()
    assert md.splitlines()[2].startswith("The pretrained head reaches a test mean AP of")
    assert "| trivial (constant) |" in md.split("## Run")[0]

    head = json.loads((out / "head.json").read_text())
    th = head["object_thresholds"]
    assert head["version"] == 2 and dict(zip(th["classes"], th["values"])) == report["calibrated"]["thresholds"]
    # validation at steps 2 and 4; the kept head is the one of the lowest validation loss (the first on a tie)
    hist = head["val_history"]
    assert head["steps"] == 4 and [h["step"] for h in hist] == [2, 4]
    best = min(hist, key=lambda h: h["val_loss"])
    assert head["best_step"] == best["step"] and head["best_val_loss"] == best["val_loss"]
    assert head["train_tiles"] == ["s0000__left", "s0000__right"]
    from safetensors.torch import load_file

    from finetune.head import HeadConfig, SemanticHead

    SemanticHead(HeadConfig.from_json(head["config"])).load_state_dict(load_file(out / "head.safetensors"))

    # `snapseg report` rebuilds tables and figures from the saved outputs, numbers unchanged
    (out / "figures" / "tsne.png").unlink()
    (out / "report.md").unlink()
    figs.figures.clear()
    assert main(["report", "--run", str(out), "--baseline", str(out), "--tsne-per-class", "10"]) == 0
    assert json.loads((out / "report.json").read_text()) == report
    assert "baseline" in (out / "report.md").read_text()
    check_report_figures(out / "figures", figs.figures, num_tiles=2, num_reports=2, trained=False)
    # the objects found within a distance are recomputed with the rest; a report written before them (version 2)
    # is rebuilt with them, equal to the run's own, and a note says the numbers differed
    assert report["version"] == 3 and set(report["objects_within"]) == {"rule", "radii_m", "1m", "0.5m"}
    assert report["headline"]["object_f1_1m"] == report["objects_within"]["1m"]["mean_f1"]
    assert "## Objects within a distance" in (out / "report.md").read_text()
    old = {k: v for k, v in report.items() if k != "objects_within"} | {"version": 2}
    old["trivial"] = {k: v for k, v in report["trivial"].items() if k not in ("objects_within", "headline")}
    (out / "report.json").write_text(json.dumps(old))
    capsys.readouterr()
    assert main(["report", "--run", str(out)]) == 0
    assert "differed from its predictions" in capsys.readouterr().out
    assert json.loads((out / "report.json").read_text()) == report

    # a head.json whose thresholds are of other classes is refused in one line (exit 2); one without loads at 0.5
    doc = json.loads((out / "head.json").read_text())
    bad = {**doc, "object_thresholds": {**doc["object_thresholds"], "classes": ["fence", "pole"]}}
    (out / "head.json").write_text(json.dumps(bad))
    capsys.readouterr()
    assert main(["report", "--run", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "head.json" in err and "object_thresholds classes" in err
    (out / "head.json").write_text(json.dumps({k: v for k, v in doc.items() if k != "object_thresholds"}))
    assert main(["report", "--run", str(out)]) == 0
    captured = capsys.readouterr()
    assert "no object_thresholds" in captured.err and "objects at 0.5" in captured.err
    rebuilt = json.loads((out / "report.json").read_text())
    assert rebuilt["calibrated"]["thresholds"] == dict.fromkeys(rebuilt["calibrated"]["thresholds"], 0.5)
    assert rebuilt["classes"] == report["classes"]  # the paper protocol and AP do not depend on the thresholds


def test_scratch_run_trains_a_fresh_mapper(city, tmp_path):
    from snapseg.infra.digests import module_digest
    from snapseg.model import NeuralMapper

    data, mapper_dir = city
    out = tmp_path / "scratch"
    args = [
        "finetune",
        "--data",
        str(data),
        "--mapper",
        str(mapper_dir),
        "--out",
        str(out),
        "--from-scratch",
        "--max-steps",
        "1",
        "--val-every",
        "1",
        "--batch-size",
        "1",
        "--hidden",
        "8",
        "--quiet",
    ]
    assert main(args) == 0
    trained = NeuralMapper.load(out / "mapper")
    torch.manual_seed(0)
    fresh = NeuralMapper(trained.config)
    pretrained = NeuralMapper.load(mapper_dir)
    # trained end to end from fresh weights (seeded like the run), not from the pretrained ones
    assert len({module_digest(trained), module_digest(fresh), module_digest(pretrained)}) == 3
    changed = [k for k, v in trained.state_dict().items() if not torch.equal(v, fresh.state_dict()[k])]
    assert any(k.startswith("image_encoder") for k in changed)
    report = json.loads((out / "report.json").read_text())
    assert report["mode"] == "scratch" and len(list((out / "predictions").glob("*.npz"))) == 2
    assert set(report["classes"]) == set(CLASSES)


def test_sweep_and_label_efficiency(city, tmp_path):
    from finetune.config import FinetuneConfig
    from finetune.sweep import sweep

    data, mapper_dir = city
    opts = FinetuneConfig(max_steps=2, val_every=2, batch_size=1, hidden=8, progress=False)
    rows = sweep(data, mapper_dir, tmp_path / "sw", [0.5, 1.0], opts, modes=("pretrained",))
    assert [(r.fraction, r.num_train_tiles) for r in rows] == [(0.5, 1), (1.0, 2)] * 2  # the runs, then trivial
    doc = json.loads((tmp_path / "sw" / "sweep.json").read_text())
    assert [r["run"] for r in doc["rows"]] == ["pretrained_f0.5", "pretrained_f1"] * 2
    assert [r["mode"] for r in doc["rows"]] == ["pretrained"] * 2 + ["trivial"] * 2
    for r in doc["rows"][2:]:  # each fraction's trivial row is its first run's
        rep = json.loads((tmp_path / "sw" / r["run"] / "report.json").read_text())["trivial"]
        h = rep["headline"]
        assert (r["mean_ap"], r["calibrated_mean_f1"], r["mean_recall"]) == (
            h["mean_ap"],
            h["calibrated_mean_f1"],
            h["mean_recall"],
        )
    # every row is its run's report.json, whose recalls are recomputed from that run's predictions
    subsets = []
    for r in doc["rows"][:2]:
        run = tmp_path / "sw" / r["run"]
        rep = json.loads((run / "report.json").read_text())
        assert (r["mode"], r["fraction"], r["num_train_tiles"], r["mean_recall"], r["mean_iou"]) == (
            rep["mode"],
            rep["train_fraction"],
            rep["num_train_tiles"],
            rep["mean_recall"],
            rep["mean_iou"],
        )
        assert (r["mean_ap"], r["calibrated_mean_f1"]) == (rep["mean_ap"], rep["calibrated"]["mean_f1"])
        again = recompute(run / "predictions")
        assert r["recall"] == {c: again[c]["recall"] for c in CLASSES}
        subsets.append(set(json.loads((run / "head.json").read_text())["train_tiles"]))
    # the labelled subsets are nested, of the sizes reported
    assert [len(t) for t in subsets] == [1, 2] and subsets[0] < subsets[1]
    for fig in ("label_efficiency.png", "label_efficiency_ap.png", "label_efficiency_f1.png"):
        assert (tmp_path / "sw" / "figures" / fig).is_file()
    assert "| trivial | 0.5 |" in (tmp_path / "sw" / "sweep.md").read_text()
    assert main(["report", "--run", str(tmp_path / "sw")]) == 0


def test_bad_inputs_name_the_file(city, tmp_path, capsys):
    data, mapper_dir = city
    out = tmp_path / "bad"
    assert main(["finetune", "--data", str(data), "--mapper", str(tmp_path / "nomapper"), "--out", str(out)]) == 2
    assert "nomapper/mapper.json" in capsys.readouterr().err
    broken = tmp_path / "city"
    shutil.copytree(data, broken)
    (broken / "rasters" / "s0001" / "right.npz").unlink()
    assert main(["finetune", "--data", str(broken), "--mapper", str(mapper_dir), "--out", str(out)]) == 2
    assert "rasters/s0001/right.npz" in capsys.readouterr().err
    assert not out.exists()


def _resplit(data, tmp_path, moves: dict[str, str]):
    """A copy of the city with segments moved to other splits (``{segment: split}``); empty splits removed."""
    root = tmp_path / "resplit"
    shutil.copytree(data, root)
    meta = json.loads((root / "dataset.json").read_text())
    for sid, split in moves.items():
        meta["splits"] = {s: [i for i in ids if i != sid] for s, ids in meta["splits"].items()}
        meta["splits"].setdefault(split, []).append(sid)
        seg = json.loads((root / "segments" / sid / "segment.json").read_text())
        seg["split"] = split
        (root / "segments" / sid / "segment.json").write_text(json.dumps(seg))
    meta["splits"] = {s: ids for s, ids in meta["splits"].items() if ids}
    (root / "dataset.json").write_text(json.dumps(meta))
    return root


@pytest.mark.parametrize(
    "moves,used,note",
    [
        ({"s0002": "val"}, ["train", "val", "val"], "no 'test' split: the 'val' split is scored"),
        ({"s0001": "train"}, ["train", "train", "test"], "no 'val' split: the thresholds and the kept state"),
    ],
)
def test_default_splits_take_the_splits_that_exist(city, tmp_path, capsys, moves, used, note):
    """Without test, val is scored; without val, the train tiles calibrate: one line says so, and report.json,
    report.md and head.json record the splits used."""
    data = _resplit(city[0], tmp_path, moves)
    out = tmp_path / "run"
    assert main(["finetune", "--data", str(data), "--mapper", str(city[1]), "--out", str(out), *FAST]) == 0
    cap = capsys.readouterr()
    lines = [ln for ln in cap.out.splitlines() if "numbers are optimistic" in ln]
    assert len(lines) == 1 and note in lines[0] and f"(--splits {','.join(used)})" in lines[0]
    report = json.loads((out / "report.json").read_text())
    assert [report["splits"][r] for r in ("train", "val", "test")] == used and report["split"] == used[2]
    assert report["splits"]["note"] in lines[0]
    assert f"{report['num_test_tiles']} {used[2]} tiles" in cap.out
    assert f"- splits: train `{used[0]}`, val `{used[1]}`, test `{used[2]}`" in (out / "report.md").read_text()
    assert json.loads((out / "head.json").read_text())["options"]["splits"] == used
    scored = {"s0001", "s0002"} if used[2] == "val" else {"s0002"}  # the segments of the scored split
    assert {p.stem.split("__")[0] for p in (out / "predictions").glob("*.npz")} == scored


def test_no_train_split_or_nothing_to_score_is_refused(city, tmp_path, capsys):
    data = _resplit(city[0], tmp_path, {"s0000": "val"})
    out = tmp_path / "run"
    assert main(["finetune", "--data", str(data), "--mapper", str(city[1]), "--out", str(out), *FAST]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "dataset.json" in err[0] and "no 'train' split with tiles" in err[0]
    only_train = _resplit(city[0], tmp_path / "b", {"s0001": "train", "s0002": "train"})
    assert main(["finetune", "--data", str(only_train), "--mapper", str(city[1]), "--out", str(out), *FAST]) == 2
    assert "no val or test split to score on" in capsys.readouterr().err
    # splits named explicitly must exist
    assert (
        main(
            [
                "finetune",
                "--data",
                str(only_train),
                "--mapper",
                str(city[1]),
                "--out",
                str(out),
                *FAST,
                "--splits",
                "train,val,test2",
            ]
        )
        == 2
    )
    assert "no tiles in split(s) val, test2" in capsys.readouterr().err
    assert not out.exists()
