"""The demo page's lead (snapseg.app.demo_report) on a hand-made summary: the headline table is summary.json's
numbers, the sentence states the ratio to the trivial row, runs that did not run are left out, the objects
found within a distance follow (object F1 @ 1 m first), and the page starts with them."""

from pathlib import Path

import numpy as np

from helpers.page_tables import FMT, tables
from snapseg.app.demo_report import headline_sentence, headline_table, objects_table, write_demo_report
from snapseg.data.classes import CLASSES


def _report(mode: str, ap: float, f1: float, recall: float) -> dict:
    classes = {c: {"ap": ap, "recall": recall, "support": 10} for c in CLASSES}
    headline = {"mean_ap": ap, "calibrated_mean_f1": f1, "mean_recall": recall}
    return {"mode": mode, "classes": classes, "mean_ap": ap, "mean_recall": recall, "steps": 7, "headline": headline}


def _summary() -> dict:
    return {
        "stage_seconds": {"synth": 1.0},
        "finetune": {
            "pretrained": _report("pretrained", 0.45, 0.40, 0.70),
            "random": _report("random", 0.30, 0.25, 0.66),
            "imagenet": None,
            "scratch": _report("scratch", 0.20, 0.18, 0.55),
            "trivial": _report("trivial", 0.09, 0.12, 0.60),
        },
    }


def test_headline_table_and_sentence_are_the_summary_numbers():
    summary = _summary()
    table = headline_table(summary)
    assert table.header == ["run", "mean AP", "calibrated mean F1", "mean recall (paper)"]
    assert table.rows == [
        ["pretrained", 0.45, 0.40, 0.70],
        ["random", 0.30, 0.25, 0.66],
        ["scratch", 0.20, 0.18, 0.55],
        ["trivial", 0.09, 0.12, 0.60],
    ]
    text = headline_sentence(summary)
    assert "mean AP of 0.450, 5.0x the trivial constant's 0.090 (controls: random 0.300, scratch 0.200)" in text
    assert "calibrated mean F1 0.400 (trivial 0.120)" in text and "mean recall 0.700 (trivial 0.600)" in text
    assert headline_sentence({"finetune": {"pretrained": None}}) == "The pretrained fine-tuning run has not finished."
    assert "init seed" not in text  # the reports say nothing of their mapper's seed
    summary["finetune"]["random"]["mapper_weights"] = "fresh (seed 3)"
    assert "Each frozen control shows one init seed (random: fresh (seed 3))" in headline_sentence(summary)


OBJECT_COLUMNS = ["object F1 @ 1 m", "object AP @ 1 m", "object F1 @ 0.5 m", "object AP @ 0.5 m"]


def _with_objects(summary: dict) -> dict:
    """The pretrained report with an objects_within block (the others have none, as reports before it)."""
    pole = {"f1": 0.5, "ap": 0.4, "support": 6}
    summary["finetune"]["pretrained"]["objects_within"] = {
        "1m": {"mean_f1": 0.3, "mean_ap": 0.2, "classes": {"pole": pole}},
        "0.5m": {"mean_f1": 0.1, "mean_ap": 0.05, "classes": {}},
    }
    return summary


def test_objects_table_leads_with_object_f1_at_1m():
    table = objects_table(_with_objects(_summary()))
    assert table.header == ["run", *OBJECT_COLUMNS]
    assert table.rows[0] == ["pretrained", 0.3, 0.2, 0.1, 0.05] and table.rows[1] == ["random", None, None, None, None]
    assert [r[0] for r in table.rows] == ["pretrained", "random", "scratch", "trivial"]


def test_page_leads_with_the_headline(tmp_path):
    from matplotlib.figure import Figure

    out = tmp_path / "demo"
    fig = Figure(figsize=(2, 1))
    fig.add_subplot().imshow(np.zeros((2, 2)))
    (out / "finetune-pretrained" / "figures").mkdir(parents=True)
    fig.savefig(out / "finetune-pretrained" / "figures" / "rasters.png")
    summary = _with_objects(_summary())
    page = Path(write_demo_report(out, summary)).read_text()
    first, objects = tables(page)[:2]
    assert objects[0] == ["run", *OBJECT_COLUMNS] and objects[1] == ["pretrained", *map(FMT, (0.3, 0.2, 0.1, 0.05))]
    (per_class,) = [t for t in tables(page) if t[0][0] == "object"]
    assert per_class[0][1] == "F1 @ 1 m (pretrained)" and per_class[2][:2] == ["pole", FMT(0.5)]
    for row in first[1:]:
        h = summary["finetune"][row[0]]["headline"]
        assert row[1:] == [FMT(h["mean_ap"]), FMT(h["calibrated_mean_f1"]), FMT(h["mean_recall"])]
    lead = page.split("<h2>")[1]
    assert lead.startswith("Semantic maps</h2>") and 'src="figures/ap.png"' in lead and "rasters.png" in lead
    assert (out / "report" / "figures" / "ap.png").is_file() and (out / "report" / "figures" / "rasters.png").is_file()
