"""The demo's static report page, DIR/report/index.html, from the stages' saved outputs.

Figures are copied into DIR/report/figures/ so the folder can be moved or shared as a whole. The folder is
built beside its place and swapped in whole (snapseg.atomic.atomic_dir): a killed run leaves the previous
report or the new one, never a mix.
"""

from __future__ import annotations

import shutil
from pathlib import Path

from .atomic import atomic_dir
from .classes import CLASSES
from .html_report import Section, Table, write_page

FIGURE_SOURCES = (  # (stage folder, section title)
    ("localize", "Localization"),
    ("finetune-pretrained", "Fine-tuning on the frozen pretrained mapper"),
    ("finetune-random", "Control: fine-tuning on a frozen, randomly initialised mapper"),
    ("finetune-scratch", "Baseline: fine-tuning from scratch"),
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


def _class_table(summary: dict) -> Table:
    runs = {m: r or {"classes": {}} for m, r in summary["finetune"].items()}
    rows = []
    for c in CLASSES:
        cells = [r["classes"].get(c, {}) for r in runs.values()]
        rows.append([c, *(x.get("recall") for x in cells), *(x.get("iou") for x in cells), cells[0].get("support")])
    rows.append(
        ["mean", *(r.get("mean_recall") for r in runs.values()), *(r.get("mean_iou") for r in runs.values()), None]
    )
    rows.append(["head steps", *(r.get("steps") for r in runs.values()), *([None] * len(runs)), None])
    return Table(
        ["class", *(f"recall ({m})" for m in runs), *(f"IoU ({m})" for m in runs), "support (cells)"],
        rows,
        "Per-class semantic metrics on the test split (accumulated over all test tiles): the pretrained "
        "mapper, the frozen random-init control (same head steps) and the scratch baseline",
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
        sections = [
            Section(
                "Pipeline",
                "Synthetic city -> rasters -> pretraining -> localization -> fine-tuning.",
                [Table(["stage", "seconds"], [[k, v] for k, v in times.items()], "Wall time per stage")],
                data_figs,
            ),
            Section("Pretraining", tables=_pretrain_table(summary)),
            Section("Semantic mapping", tables=[_class_table(summary)]),
        ]
        for stage, title in FIGURE_SOURCES:
            tables = _localization_tables(summary.get("localization")) if stage == "localize" else []
            sections.append(Section(title, tables=tables, figures=_copy_figures(out, stage, figs_dir)))
        write_page(report / "index.html", "snapseg demo report", sections)
    return out / "report" / "index.html"
