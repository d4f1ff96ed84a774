"""A reduced `snapseg demo` (tiny city) end to end: every output exists, summary.json carries the stage
reports, the reported numbers equal those recomputed from the saved predictions, and the report page
loads in headless Chromium with no console errors and every image present."""

import json
import os
import shutil

import pytest

from helpers.page_tables import FMT, Rows, tables
from helpers.semantic_check import recompute
from snapseg.app.cli import main
from snapseg.app.demo import FINETUNE_RUNS
from snapseg.data.classes import CLASSES

pytestmark = pytest.mark.slow

ARGS = [
    "--preset",
    "tiny",
    "--segments",
    "3",
    "--pretrain-preset",
    "tiny",
    "--backbone",  # ImageNet weights: the ImageNet-init controls run too
    "efficientnet_lite0",
    "--budget-minutes",
    "4",
    "--pretrain-steps",
    "10",
    "--finetune-steps",
    "6",
    "--max-queries",
    "2",
    "--workers",
    "1",
    "--solvers",
    "ransac,voting",
]


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo") / "out"
    assert main(["demo", "--out", str(out), *ARGS]) == 0
    return out


def _city_counts(data, max_queries):
    """The demo's work counted from the dataset's JSON files: tiles per split, the heads' half of the train
    tiles, the evenly spread test queries and their tiles, two localization controls."""
    splits = json.loads((data / "dataset.json").read_text())["splits"]
    tiles = {
        s: sum(len(json.loads((data / "segments" / g / "segment.json").read_text())["tiles"]) for g in ids)
        for s, ids in splits.items()
    }
    queries = [json.loads(line) for line in (data / "queries.jsonl").read_text().splitlines()]
    test = [q for q in queries if q["segment"] in splits["test"]]
    picked = [test[round(i * (len(test) - 1) / (max_queries - 1))] for i in range(max_queries)]
    return {
        "train_tiles": max(1, round(0.5 * tiles["train"])),
        "val_tiles": tiles["val"],
        "test_tiles": tiles["test"],
        "query_tiles": len({(q["segment"], q["tile"]) for q in picked}),
        "queries": max_queries,
        "controls": 2,
    }


def test_every_output_exists(demo):
    for rel in (
        "data/dataset.json",
        "data/queries.jsonl",
        "pretrain/mapper.json",
        "pretrain/mapper.safetensors",
        "pretrain/objective.json",
        "localize/summary.json",
        "localize/errors.csv",
        "finetune-pretrained/report.json",
        "finetune-random/report.json",
        "finetune-scratch/report.json",
        "report/index.html",
        "summary.json",
    ):
        assert (demo / rel).is_file(), rel
    assert len(list((demo / "data" / "rasters").rglob("*.npz"))) == 6  # 3 segments x 2 tiles
    for run in ("finetune-pretrained", "finetune-random", "finetune-scratch"):
        assert sorted(p.stem for p in (demo / run / "predictions").glob("*.npz")) == ["s0002__left", "s0002__right"]


def test_summary_matches_stage_outputs(demo):
    summary = json.loads((demo / "summary.json").read_text())
    assert set(summary["stage_seconds"]) >= {
        "synth",
        "rasterize",
        "pretrain",
        "localize",
        "finetune-pretrained",
        "finetune-random",
        "finetune-scratch",
        "report",
    }
    assert summary["localization"] == json.loads((demo / "localize" / "summary.json").read_text())
    variants = ("multi", "streetview", "aerial")
    assert set(summary["localization"]) == (
        {f"{s}-{m}" for s in ("ransac", "voting") for m in variants}
        | {"random-ransac-multi", "imagenet-ransac-multi", "chance"}
    )
    curve = summary["pretrain"]["validation"]
    assert curve and all({"step", "loss", "loss_chance", "point_rank"} <= set(r) for r in curve)
    assert set(summary["finetune"]) == set(FINETUNE_RUNS) | {"trivial"}
    for mode, run in FINETUNE_RUNS.items():
        report = summary["finetune"][mode]
        if report is None:  # a control that does not apply to this mapper (no ImageNet backbone)
            assert mode == "imagenet" and not (demo / run / "report.json").exists()
            continue
        assert report == json.loads((demo / run / "report.json").read_text())
        again = recompute(demo / run / "predictions")
        assert set(report["classes"]) == set(CLASSES)
        for name in CLASSES:
            for key in ("recall", "precision", "iou", "f1", "support"):
                assert report["classes"][name][key] == pytest.approx(again[name][key]), (mode, name, key)
    # the trivial row is the pretrained run's (the runs share the test split and train fraction)
    trivial = summary["finetune"]["trivial"]
    assert trivial == {"mode": "trivial", **summary["finetune"]["pretrained"]["trivial"]}
    assert trivial["headline"]["mean_ap"] > 0
    # the control: the run's mapper config, other (fresh) weights, the same number of head steps
    pre, rnd = summary["finetune"]["pretrained"], summary["finetune"]["random"]
    assert rnd["mapper_weights"].startswith("fresh") and pre["mapper_weights"] == "pretrained"
    assert rnd["mapper_digest"] != pre["mapper_digest"] and rnd["steps"] == pre["steps"]
    # the ImageNet-init control: the mapper as pretraining started it (the pretraining seed), same head steps
    img = summary["finetune"]["imagenet"]
    assert img["mode"] == "imagenet" and img["steps"] == pre["steps"] and "(seed 0)" in img["mapper_weights"]
    assert len({img["mapper_digest"], rnd["mapper_digest"], pre["mapper_digest"]}) == 3
    assert summary["budget"]["minutes"] == 4 and set(summary["budget"]["stage_training_minutes"]) >= {"pretrain"}
    assert summary["budget"]["plan"]["work"] == _city_counts(demo / "data", max_queries=2)
    assert set(summary["budget"]["plan"]["fixed_seconds"]) >= {"pretrain", "localize", "finetune-scratch"}
    page = (demo / "report" / "index.html").read_text()
    assert "recall (random)" in page and "AP (trivial)" in page and "random-ransac-multi" in page and "chance" in page
    assert "AP (imagenet)" in page and "imagenet-ransac-multi" in page


def test_report_page_leads_with_the_headline_table_of_summary(demo):
    """The page's first table is summary.json's headline numbers: each run that ran, then the trivial row."""
    summary = json.loads((demo / "summary.json").read_text())
    page = (demo / "report" / "index.html").read_text()
    first = tables(page)[0]
    assert first[0] == ["run", "mean AP", "calibrated mean F1", "mean recall (paper)"]
    runs = {m: r for m, r in summary["finetune"].items() if r}  # summary.json's keys are sorted
    labels = [r[0] for r in first[1:]]
    assert sorted(labels) == sorted(runs) and labels[0] == "pretrained" and labels[-1] == "trivial"
    for row in first[1:]:
        h = runs[row[0]]["headline"]
        assert row[1:] == [FMT(h["mean_ap"]), FMT(h["calibrated_mean_f1"]), FMT(h["mean_recall"])], row[0]
    # the sentence before it, and the per-class AP chart and rasters after it, come before any other section
    lead = page.split("<h2>")[1]
    assert (
        lead.startswith("Semantic maps</h2>") and "mean AP of " + FMT(runs["pretrained"]["headline"]["mean_ap"]) in lead
    )
    assert 'src="figures/ap.png"' in lead and 'src="figures/rasters.png"' in lead


def test_report_page_numbers_equal_summary(demo):
    """Every per-class AP/recall cell and every localization recall on the page is summary.json's value."""
    summary = json.loads((demo / "summary.json").read_text())
    page = (demo / "report" / "index.html").read_text()
    parser = Rows()
    parser.feed(page)
    rows: dict[str, list[str]] = {}
    for r in parser.rows:  # the first row of each name: the class table, then the main localization table
        if r:
            rows.setdefault(r[0], r[1:])
    (header,) = [t[0] for t in tables(page) if t[0][0] == "class"]
    columns = [(h.split(" (")[0], h.split("(")[1].rstrip(")")) for h in header[1:-1]]  # (metric, run)
    assert {m for _, m in columns} == {m for m, r in summary["finetune"].items() if r}
    for name in CLASSES:
        want = [FMT(summary["finetune"][m]["classes"][name][k.lower()]) for k, m in columns]
        assert rows[name][: len(columns)] == want, name
    means = [FMT(summary["finetune"][m][f"mean_{k.lower()}"]) for k, m in columns]
    assert rows["mean"][: len(columns)] == means
    for variant, s in summary["localization"].items():
        cells = rows[variant]
        for key in ("1m_2deg", "2.5m_5deg", "5m_10deg"):
            assert FMT(s["recall"][key]) in cells, (variant, key)


def test_rerun_resumes_without_recomputing(demo, capsys):
    before = (demo / "pretrain" / "mapper.safetensors").stat().st_mtime_ns
    assert main(["demo", "--out", str(demo), *ARGS]) == 0
    printed = capsys.readouterr().out
    assert printed.count("done already, skipped") == 7  # all but rasterize (which skips its tiles itself)
    assert (demo / "pretrain" / "mapper.safetensors").stat().st_mtime_ns == before


def _chromium() -> tuple[str, str] | None:
    browser = shutil.which("chromium") or shutil.which("chromium-browser")
    driver = shutil.which("chromedriver")
    return (browser, driver) if browser and driver else None


@pytest.mark.skipif(
    _chromium() is None and not os.environ.get("CI"),
    reason="needs Debian's chromium + chromium-driver (.ci/run installs them; required in CI)",
)
def test_report_page_loads_in_headless_chromium(demo):
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    browser, driver_path = _chromium()
    opts = webdriver.ChromeOptions()
    opts.binary_location = browser
    for flag in (
        "--headless=new",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-dev-shm-usage",
        "--no-first-run",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        f"--user-data-dir={demo / 'chromium-profile'}",
    ):
        opts.add_argument(flag)
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    drv = webdriver.Chrome(service=Service(driver_path), options=opts)
    try:
        page = demo / "report" / "index.html"
        drv.get(page.as_uri())
        images = drv.execute_script(
            "return Array.from(document.images).map(i => [i.getAttribute('src'), i.complete && i.naturalWidth > 0]);"
        )
        errors = [e for e in drv.get_log("browser") if e["level"] in ("SEVERE", "ERROR")]
        title = drv.title
    finally:
        drv.quit()
    assert title == "snapseg demo report"
    assert not errors, errors
    assert len(images) >= 4
    for src, loaded in images:
        assert (page.parent / src).is_file() and loaded, src


def test_kill_9_during_the_demo_then_rerun_completes_with_the_same_data(demo, tmp_path, capsys):
    """SIGKILL mid-pretraining (two steps logged, before its first checkpoint at the last step): the rerun
    keeps the finished stages, recognises the pretraining folder as not started, trains it afresh and
    completes; the deterministic stages' files (dataset, rasters) equal the uninterrupted demo's byte for
    byte. (Resuming from a checkpoint after a kill is tests/test_faults.py's.)"""
    from test_faults import assert_same_outputs

    from helpers.fault_run import kill_when

    out = tmp_path / "out"
    metrics = out / "pretrain" / "logs" / "version_0" / "metrics.csv"
    kill_when(
        ["demo", "--out", str(out), *ARGS],
        lambda: metrics.is_file() and len(metrics.read_text().splitlines()) > 2,
        [("pretrain.module", "PretrainModule.training_step", 0.5)],
    )
    assert not (out / "summary.json").exists() and not (out / "pretrain" / "checkpoints" / "last.ckpt").exists()
    synth_mtime = (out / "data" / "dataset.json").stat().st_mtime_ns
    capsys.readouterr()
    assert main(["demo", "--out", str(out), *ARGS]) == 0
    assert "held no checkpoint" in capsys.readouterr().err  # a note: stderr
    assert (out / "data" / "dataset.json").stat().st_mtime_ns == synth_mtime  # done stages were not redone
    assert_same_outputs(demo / "data", out / "data")
    assert sorted(p.name for p in (out / "pretrain" / "logs").iterdir()) == ["version_0"]  # the dead attempt's went
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary["finetune"]) == set(FINETUNE_RUNS) | {"trivial"}
    assert all(r for m, r in summary["finetune"].items() if m != "imagenet")
    assert not list(out.rglob(".*.tmp*"))
