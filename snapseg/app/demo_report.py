"""The demo's static report page, DIR/report/index.html, from the stages' saved outputs.

The page leads with the answer: one sentence and one table (the fine-tuned heads and the trivial row by mean
AP, calibrated mean F1 and the paper's mean recall, the numbers of summary.json), the objects found within a
distance (object F1 @ 1 m first, beside the instance AP), the per-class AP chart of the runs and the pretrained
head's predicted against GT rasters. Figures are copied into DIR/report/figures/ so the folder can be moved or
shared as a whole. The folder is built beside its place and swapped in whole
(snapseg.infra.atomic.atomic_dir): a killed run leaves the previous report or the new one, never a mix.
"""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

from finetune.figures import class_bars
from finetune.instances import HEADLINE_RADIUS_M, lead_numbers, radius_key
from finetune.report import save_figure
from snapseg.data.classes import CLASSES, OBJECT_CLASSES
from snapseg.infra.atomic import atomic_dir

from .html_report import Section, Table, write_page

FIGURE_SOURCES = (  # (stage folder, section title)
    ("localize", "Localization"),
    ("finetune-pretrained", "Fine-tuning on the frozen pretrained mapper"),
    ("finetune-random", "Control: fine-tuning on a frozen, randomly initialised mapper"),
    ("finetune-imagenet", "Control: fine-tuning on the frozen mapper as pretraining started it (ImageNet backbone)"),
    ("finetune-scratch", "Baseline: fine-tuning from scratch"),
)
HEADLINE = (  # (report.json "headline" key, column name)
    ("mean_ap", "mean AP"),
    ("calibrated_mean_f1", "calibrated mean F1"),
    ("mean_recall", "mean recall (paper)"),
)
CONSOLE_HEADLINE = (
    ("mean_ap", "mean AP"),
    ("calibrated_mean_f1", "calibrated mean F1"),
    ("mean_recall", "mean recall"),
)


def _copy_figures(out: Path, stage: str, dest: Path) -> list[tuple[str, str]]:
    figs = []
    for png in sorted((out / stage).rglob("*.png")):
        if "predictions" in png.parts or "cache" in png.parts:
            continue
        rel = png.relative_to(out / stage)
        target = dest / stage / rel
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(png, target)  # into the report's temporary folder
        figs.append((str(target.relative_to(dest.parent)), f"{stage}: {rel.with_suffix('')}"))
    return figs


def _runs(summary: dict) -> dict[str, dict]:
    """The fine-tuning entries of summary.json that ran (mode -> report; "trivial" -> the trivial row)."""
    return {m: r for m, r in (summary.get("finetune") or {}).items() if r}


def headline_table(summary: dict) -> Table:
    """The page's first table: each run's (and the trivial row's) headline numbers, as summary.json holds them."""
    rows = [[m, *(r.get("headline", {}).get(k) for k, _ in HEADLINE)] for m, r in _runs(summary).items()]
    return Table(
        ["run", *(name for _, name in HEADLINE)],
        rows,
        "Semantic maps on the test split: mean average precision (threshold-free), mean F1 with objects at "
        "thresholds calibrated on val, and the paper's mean recall; trivial = the best constant prediction",
    )


def objects_table(summary: dict) -> Table:
    """The objects found within a distance of each run and the trivial row: object F1 @ 1 m, its instance AP,
    then the same at the other radii (report.json's ``objects_within``; a dash where a report has none)."""
    return Table(
        ["run", *lead_numbers({})],
        [[m, *lead_numbers(r).values()] for m, r in _runs(summary).items()],
        "Objects found within a distance on the test split: instances (8-connected components at the calibrated "
        "thresholds) matched one to one to the true instances by centroid; mean F1 and instance AP over the "
        "object classes",
    )


def _object_class_table(summary: dict) -> Table:
    """Per object class, each run's F1 and instance AP within the headline radius, and the true instances."""
    runs = _runs(summary)
    key = radius_key(HEADLINE_RADIUS_M)
    rows = []
    for c in OBJECT_CLASSES:
        cells = [((r.get("objects_within") or {}).get(key) or {}).get("classes", {}).get(c, {}) for r in runs.values()]
        support = next((x.get("support") for x in cells if x), None)
        rows.append([c, *(x.get("f1") for x in cells), *(x.get("ap") for x in cells), support])
    return Table(
        [
            "object",
            *(f"F1 @ {HEADLINE_RADIUS_M:g} m ({m})" for m in runs),
            *(f"AP @ {HEADLINE_RADIUS_M:g} m ({m})" for m in runs),
            "true instances",
        ],
        rows,
        f"Objects found within {HEADLINE_RADIUS_M:g} m per class on the test split (instances accumulated over "
        "all test tiles)",
    )


def headline_sentence(summary: dict) -> str:
    """One sentence: the pretrained head against the trivial row and each control, by mean AP."""
    runs = _runs(summary)
    pre, trivial = runs.get("pretrained"), runs.get("trivial")
    if not pre:
        return "The pretrained fine-tuning run has not finished."
    h = pre.get("headline", {})
    f = lambda v: "n/a" if v is None else f"{v:.3f}"  # noqa: E731
    text = f"The head on the pretrained mapper reaches a test mean AP of {f(h.get('mean_ap'))}"
    t = (trivial or {}).get("headline", {})
    if h.get("mean_ap") is not None and t.get("mean_ap"):
        text += f", {h['mean_ap'] / t['mean_ap']:.1f}x the trivial constant's {f(t['mean_ap'])}"
    controls = [
        f"{m} {f(r.get('headline', {}).get('mean_ap'))}" for m, r in runs.items() if m not in ("pretrained", "trivial")
    ]
    if controls:
        text += f" (controls: {', '.join(controls)})"
    seeds = [
        f"{m}: {r['mapper_weights']}" for m, r in runs.items() if m in ("random", "imagenet") and "mapper_weights" in r
    ]
    return (
        text + f"; calibrated mean F1 {f(h.get('calibrated_mean_f1'))} (trivial {f(t.get('calibrated_mean_f1'))}), "
        f"mean recall {f(h.get('mean_recall'))} (trivial {f(t.get('mean_recall'))})."
        + (
            f" Each frozen control shows one init seed ({'; '.join(seeds)}); bench/bench_control_seeds.py scores "
            "three init seeds per control and three labelled subsets."
            if seeds
            else ""
        )
    )


def _ap_chart(summary: dict, dest: Path) -> list[tuple[str, str]]:
    """The per-class AP bars of every run and the trivial row, drawn into ``dest`` (the report's figures/)."""

    runs = _runs(summary)
    if not runs:
        return []
    save_figure(class_bars(runs, "ap"), dest / "ap.png")
    return [(f"{dest.name}/ap.png", "per-class average precision of each fine-tuned head and the trivial row")]


def _class_table(summary: dict) -> Table:
    runs = _runs(summary)
    rows = []
    for c in CLASSES:
        cells = [r["classes"].get(c, {}) for r in runs.values()]
        support = next((x.get("support") for x in cells if x), None)
        rows.append([c, *(x.get("ap") for x in cells), *(x.get("recall") for x in cells), support])
    rows.append(
        ["mean", *(r.get("mean_ap") for r in runs.values()), *(r.get("mean_recall") for r in runs.values()), None]
    )
    rows.append(["head steps", *(r.get("steps") for r in runs.values()), *([None] * len(runs)), None])
    return Table(
        ["class", *(f"AP ({m})" for m in runs), *(f"recall ({m})" for m in runs), "support (cells)"],
        rows,
        "Per-class semantic metrics on the test split (accumulated over all test tiles): the pretrained "
        "mapper, the frozen controls (same head steps), the scratch baseline and the trivial constant",
    )


def _pretrain_table(summary: dict) -> list[Table]:
    curve = (summary.get("pretrain") or {}).get("validation") or []
    keys = ("loss", "loss_chance", "point_rank", "recall_1m_2deg", "recall_2m_5deg", "recall_5m_10deg", "err_t")
    rows = [[r["step"], *(r.get(k) for k in keys)] for r in curve]
    if not rows:
        return []
    return [
        Table(
            ["step", *keys],
            rows,
            "Pretraining validation curve (val split; point_rank 0.5 = chance, 0 = "
            "every query cell's GT location is its best match)",
        )
    ]


def _localization_tables(loc: dict | None) -> list[Table]:
    if not loc:
        return []
    rows, split_rows = [], []
    for name, s in sorted(loc.items()):  # "<solver>-<modality>" -> summary (percent)
        r, a = s["recall"], s["auc"]
        rows.append(
            [
                name,
                s["queries"],
                r["1m_2deg"],
                r["2.5m_5deg"],
                r["5m_10deg"],
                a["2.5m_5deg"],
                a["5m_10deg"],
                s.get("seconds_per_query"),
            ]
        )
        for split, ss in sorted(s.get("splits", {}).items()):
            split_rows.append([name, split, ss["queries"], ss["auc"]["2.5m_5deg"], ss["auc"]["5m_10deg"]])
    return [
        Table(
            ["solver-modality", "queries", "R@1m/2°", "R@2.5m/5°", "R@5m/10°", "AUC 2.5m/5°", "AUC 5m/10°", "s/query"],
            rows,
            "Single-image localization on the held-out test area (recall and AUC in %)",
        ),
        Table(
            ["solver-modality", "split", "queries", "AUC 2.5m/5°", "AUC 5m/10°"],
            split_rows,
            "AUC per difficulty split (easy / medium / hard by distance and angle to the closest map view)",
        ),
    ]


def write_demo_report(out: Path, summary: dict) -> Path:
    """Write DIR/report/ (index.html + figures/) as a whole; returns the page's path."""
    with atomic_dir(out / "report") as report:
        figs_dir = report / "figures"
        sheets = sorted((out / "data" / "segments").glob("*/contact_sheet.png"))[:2]
        data_figs = []
        for sheet in sheets:
            target = figs_dir / "data" / f"{sheet.parent.name}_contact_sheet.png"
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(sheet, target)
            data_figs.append((str(target.relative_to(report)), f"contact sheet of segment {sheet.parent.name}"))
        times = summary.get("stage_seconds", {})
        budgets = summary.get("budget", {}).get("stage_training_minutes", {})
        plan = summary.get("budget", {}).get("plan") or {}
        planned = plan.get("fixed_seconds", {})
        figs_dir.mkdir(parents=True, exist_ok=True)
        rasters = out / "finetune-pretrained" / "figures" / "rasters.png"
        lead_figs = _ap_chart(summary, figs_dir)
        if rasters.is_file():
            shutil.copyfile(rasters, figs_dir / "rasters.png")
            lead_figs.append(
                (
                    "figures/rasters.png",
                    "pretrained head: ground truth against prediction (objects at their calibrated thresholds)",
                )
            )
        sections = [
            Section(
                "Semantic maps",
                headline_sentence(summary),
                [headline_table(summary), objects_table(summary)],
                lead_figs,
            ),
            Section(
                "Pipeline",
                "Synthetic city -> rasters -> pretraining -> localization -> fine-tuning.",
                [
                    Table(
                        ["stage", "seconds", "training budget (minutes)", "planned fixed work (seconds)"],
                        [[k, v, budgets.get(k, ""), planned.get(k, "")] for k, v in times.items()],
                        f"Wall time per stage against a budget of {summary.get('budget', {}).get('minutes', '?')} "
                        "minutes: each training stage got its share of the time left when it started, once the "
                        "fixed work of the stages after it was set aside"
                        + (f" (priced at {plan['map_seconds']:.2f} s per neural map on this machine)" if plan else ""),
                    )
                ],
                data_figs,
            ),
            Section("Pretraining", tables=_pretrain_table(summary)),
            Section("Semantic mapping", tables=[_class_table(summary), _object_class_table(summary)]),
        ]
        for stage, title in FIGURE_SOURCES:
            tables = _localization_tables(summary.get("localization")) if stage == "localize" else []
            sections.append(Section(title, tables=tables, figures=_copy_figures(out, stage, figs_dir)))
        write_page(report / "index.html", "snapseg demo report", sections)
    return out / "report" / "index.html"


def print_summary(summary: dict) -> None:
    """The demo's numbers on the console: the heads' semantic and object scores, per-class AP, the last
    pretraining validation and the localization recall."""
    runs = summary["finetune"]
    fmt = lambda v: "   -  " if v is None else f"{v:6.3f}"  # noqa: E731
    print("\nsemantic maps        " + "".join(f"{m:>12}" for m in runs))
    for key, name in CONSOLE_HEADLINE:
        print(f"  {name:<18} " + "".join(f"      {fmt((r or {}).get('headline', {}).get(key))}" for r in runs.values()))
    print("\nobject instances     " + "".join(f"{m:>12}" for m in runs))
    for name in lead_numbers({}):
        vals = [lead_numbers(r or {})[name] for r in runs.values()]
        print(f"  {name:<18} " + "".join(f"      {fmt(v)}" for v in vals))
    print("\nper-class AP         " + "".join(f"{m:>12}" for m in runs) + "   support")
    for c in CLASSES:
        vals = [(r or {}).get("classes", {}).get(c, {}) for r in runs.values()]
        print(f"  {c:<18} " + "".join(f"      {fmt(v.get('ap'))}" for v in vals) + f"   {vals[0].get('support', '-')}")
    curve = summary.get("pretrain", {}).get("validation") or []
    if curve:
        last = curve[-1]
        print(f"\npretraining: val loss {last.get('loss')} (chance {last.get('loss_chance')}) at step {last['step']}")
    print("\nlocalization recall in % (1m/2deg, 2.5m/5deg, 5m/10deg) and AUC 2.5m/5deg:")
    for name, s in sorted((summary.get("localization") or {}).items()):
        r = s["recall"]
        print(
            f"  {name:<27} {fmt(r['1m_2deg'])} {fmt(r['2.5m_5deg'])} {fmt(r['5m_10deg'])}   {fmt(s['auc']['2.5m_5deg'])}"
        )
    sys.stdout.flush()
