"""Writing a run's report: figures/*.png, report.md (tables) and report.json (written last: a run folder
without report.json is incomplete). Everything is rebuilt from files in the run folder, so
`snapseg report` (:func:`rebuild`) and `snapseg finetune` share this code.

report.md leads with the answer: one sentence and one table (this run, its baselines and the trivial row by
mean AP, calibrated mean F1 and the paper's mean recall), the per-class AP chart, predicted against GT
rasters of four test tiles (objects at the calibrated thresholds); then the objects found within a distance
(led by object F1 @ 1 m beside the instance AP, one per-class table per radius); the detailed tables follow.
"""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path

import numpy as np

from snapseg.data.classes import CLASSES, OBJECT_CLASSES, SURFACE_CLASSES
from snapseg.data.outputs import FinetuneRun, FinetuneSweep
from snapseg.infra.atomic import atomic_path, read_json, write_json, write_text
from snapseg.infra.errors import InputError

from . import figures
from .features import load_cached
from .instances import RADII_M, lead_numbers, radius_key
from .scoring import REPORT_FORMAT, build_report, metrics_from_predictions, sweep_row
from .thresholds import read_thresholds

HEADLINE = (  # (report.json "headline" key, column name)
    ("mean_ap", "mean AP"),
    ("calibrated_mean_f1", "calibrated mean F1"),
    ("mean_recall", "mean recall (paper)"),
)
TRIVIAL_LABEL = "trivial (constant)"


def _fmt(v, pct: bool = True) -> str:
    if v is None:
        return "n/a"
    return f"{100 * v:.1f}" if pct else str(v)


def markdown_table(report: dict) -> str:
    """Per-class table of one report, the paper's protocol (objects at 0.5) and AP (percentages; n/a = no
    support / nothing predicted)."""
    lines = [
        "| class | kind | AP | recall | precision | F1 | IoU | support |",
        "|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for name in CLASSES:
        c = report["classes"][name]
        lines.append(
            f"| {name} | {c['kind']} | {_fmt(c.get('ap'))} | {_fmt(c['recall'])} | {_fmt(c['precision'])} "
            f"| {_fmt(c.get('f1'))} | {_fmt(c['iou'])} | {c['support']} |"
        )
    for label, g in (
        ("**mean** (classes with support)", report),
        *((f"mean {k}s", report[k]) for k in ("surface", "object")),
    ):
        lines.append(
            f"| {label} | | {_fmt(g.get('mean_ap'))} | {_fmt(g['mean_recall'])} | {_fmt(g.get('mean_precision'))} "
            f"| {_fmt(g.get('mean_f1'))} | {_fmt(g['mean_iou'])} | |"
        )
    return "\n".join(lines) + "\n"


def calibrated_table(report: dict) -> str:
    """Objects at their calibrated thresholds (test precision, recall, F1, IoU in %), their means, and the
    calibrated mean F1 of all 10 classes (surfaces: argmax)."""
    cal = report["calibrated"]
    lines = ["| object | threshold | precision | recall | F1 | IoU | support |", "|---|---:|---:|---:|---:|---:|---:|"]
    for name in OBJECT_CLASSES:
        c = cal["classes"][name]
        lines.append(
            f"| {name} | {c['threshold']:.3g} | {_fmt(c['precision'])} | {_fmt(c['recall'])} | {_fmt(c['f1'])} "
            f"| {_fmt(c['iou'])} | {c['support']} |"
        )
    g = cal["object"]
    lines.append(
        f"| **mean** | | {_fmt(g['mean_precision'])} | {_fmt(g['mean_recall'])} | {_fmt(g['mean_f1'])} "
        f"| {_fmt(g['mean_iou'])} | |"
    )
    how = "calibrated on the val split (max F1)" if cal.get("calibrated", True) else "not calibrated: 0.5"
    return (
        f"Thresholds {how}. Calibrated mean F1 of all 10 classes (surfaces argmax, mean F1 "
        f"{_fmt(cal['surface']['mean_f1'])}; objects as below): **{_fmt(cal['mean_f1'])}**.\n\n"
        + "\n".join(lines)
        + "\n"
    )


def objects_markdown(report: dict, baselines: list[dict] = ()) -> str:
    """The objects found within a distance (:mod:`finetune.instances`, numbers in %): one sentence, the lead
    table (object F1 and instance AP at each radius of this run, its baselines and the trivial row), then one
    per-class table per radius."""
    runs = headline_runs(report, baselines)
    lead = lead_numbers(report)
    trivial = lead_numbers(report.get("trivial", {}))
    f1, ap = list(lead)[:2]  # the headline radius: object F1 @ 1 m and its AP
    text = (
        "Object instances (8-connected components at the calibrated thresholds) matched one to one to the true "
        "instances by centroid (AP: the instances ranked by their mean probability): "
        f"**{f1} {_fmt(lead[f1])}** (trivial {_fmt(trivial[f1])}), {ap} {_fmt(lead[ap])} "
        f"(trivial {_fmt(trivial[ap])}). All in %.\n\n"
        "| run | " + " | ".join(lead) + " |\n|---|" + "---:|" * len(lead) + "\n"
    )
    for label, r in runs.items():
        text += f"| {label} | " + " | ".join(_fmt(v) for v in lead_numbers(r).values()) + " |\n"
    for radius in RADII_M:
        block = report["objects_within"][radius_key(radius)]
        lines = [
            "| object | F1 | AP | precision | recall | TP | FP | FN | true instances |",
            "|---|---:|---:|---:|---:|---:|---:|---:|---:|",
        ]
        for name in OBJECT_CLASSES:
            c = block["classes"][name]
            lines.append(
                f"| {name} | {_fmt(c['f1'])} | {_fmt(c['ap'])} | {_fmt(c['precision'])} | {_fmt(c['recall'])} "
                f"| {c['tp']} | {c['fp']} | {c['fn']} | {c['support']} |"
            )
        lines.append(
            f"| **mean** | {_fmt(block['mean_f1'])} | {_fmt(block['mean_ap'])} | {_fmt(block['mean_precision'])} "
            f"| {_fmt(block['mean_recall'])} | | | | |"
        )
        text += f"\n### Within {radius:g} m\n\n" + "\n".join(lines) + "\n"
    return text


def headline_text(report: dict) -> str:
    """One line of a report's headline numbers beside the trivial row's (for the CLIs)."""
    h, t = report.get("headline", {}), report.get("trivial", {}).get("headline", {})
    f = lambda v: "n/a" if v is None else f"{v:.3f}"  # noqa: E731
    return ", ".join(f"{name} {f(h.get(k))} (trivial {f(t.get(k))})" for k, name in HEADLINE)


def headline_runs(report: dict, baselines: list[dict] = ()) -> dict[str, dict]:
    """{label: metrics} of the headline table: this run, its baselines (labelled by mode) and the trivial row."""
    runs = _labelled(report, list(baselines))
    if "trivial" in report:
        runs[TRIVIAL_LABEL] = report["trivial"]
    return runs


def headline_markdown(report: dict, baselines: list[dict] = ()) -> str:
    """The one sentence and the small table report.md starts with (numbers in %)."""
    runs = headline_runs(report, baselines)
    h = report.get("headline", {})
    trivial = report.get("trivial", {}).get("headline", {})
    ratio = (
        f" ({h['mean_ap'] / trivial['mean_ap']:.1f}x the trivial constant's {_fmt(trivial['mean_ap'])})"
        if h.get("mean_ap") is not None and trivial.get("mean_ap")
        else ""
    )
    others = [
        f"{label} {_fmt(r.get('headline', {}).get('mean_ap'))}"
        for label, r in list(runs.items())[1:]
        if label != TRIVIAL_LABEL
    ]
    sentence = (
        f"The {report['mode']} head reaches a test mean AP of {_fmt(h.get('mean_ap'))}{ratio}"
        + (f" against {', '.join(others)}" if others else "")
        + f", a calibrated mean F1 of {_fmt(h.get('calibrated_mean_f1'))} (trivial "
        f"{_fmt(trivial.get('calibrated_mean_f1'))}) and the paper's mean recall of {_fmt(h.get('mean_recall'))} "
        f"(trivial {_fmt(trivial.get('mean_recall'))}: recall alone rewards painting). All in %.\n\n"
    )
    lines = ["| run | " + " | ".join(c for _, c in HEADLINE) + " |", "|---|" + "---:|" * len(HEADLINE)]
    for label, r in runs.items():
        hl = r.get("headline", {})
        lines.append(f"| {label} | " + " | ".join(_fmt(hl.get(k)) for k, _ in HEADLINE) + " |")
    return sentence + "\n".join(lines) + "\n"


def comparison_table(reports: dict[str, dict], metric: str = "recall") -> str:
    """Per-class ``metric`` side by side for several labelled reports."""
    labels = list(reports)
    lines = ["| class | " + " | ".join(labels) + " |", "|---|" + "---:|" * len(labels)]
    for name in CLASSES:
        lines.append(f"| {name} | " + " | ".join(_fmt(r["classes"][name].get(metric)) for r in reports.values()) + " |")
    lines.append("| **mean** | " + " | ".join(_fmt(r.get(f"mean_{metric}")) for r in reports.values()) + " |")
    return "\n".join(lines) + "\n"


def _labelled(report: dict, baselines: list[dict]) -> dict[str, dict]:
    """{label: report} for this run and its baselines, labelled by mode (numbered if a mode repeats)."""
    out: dict[str, dict] = {}
    for r in [report, *baselines]:
        label, k = r["mode"], 2
        while label in out:
            label, k = f"{r['mode']} ({k})", k + 1
        out[label] = r
    return out


def splits_line(report: dict) -> str:
    """report.md's line on the splits used (reports written before the splits were recorded have none)."""
    sp = report.get("splits")
    if not sp:
        return ""
    note = f" ({sp['note']})" if sp.get("note") else ""
    return f"- splits: train `{sp['train']}`, val `{sp['val']}`, test `{sp['test']}`{note}\n"


def report_markdown(report: dict, baselines: list[dict] = ()) -> str:
    """report.md: the headline (sentence + table), the AP chart and the rasters, then the run's details and
    tables."""
    top = (
        f"# Semantic fine-tuning report ({report['mode']})\n\n"
        + headline_markdown(report, baselines)
        + "\n![per-class average precision of each run](figures/ap.png)\n\n"
        "![ground truth against prediction, objects at the calibrated thresholds](figures/rasters.png)\n\n"
    )
    if "objects_within" in report:
        top += "## Objects within a distance\n\n" + objects_markdown(report, baselines) + "\n"
    top += "## Run\n\n"
    head = (
        f"- data: `{report['data']}`, test split `{report['split']}` ({report['num_test_tiles']} tiles)\n"
        f"- mapper: `{report['mapper']}` ({report.get('mapper_weights', 'pretrained')} weights); head trained on "
        f"{report['num_train_tiles']} of {report['num_labelled_train_tiles']} labelled train tiles (fraction "
        f"{report['train_fraction']:g}), {report['steps']} steps, kept step {report['best_step']}\n"
        + splits_line(report)
        + f"- loss weighting: {report.get('class_weights', 'paper')}\n"
        f"- metrics in %: {report['aggregation']}\n\n"
    )
    text = top + head + "## Per class (paper protocol: argmax surfaces, objects at 0.5; AP threshold-free)\n\n"
    text += markdown_table(report)
    if "calibrated" in report:
        text += "\n## Objects at calibrated thresholds\n\n" + calibrated_table(report)
    if "trivial" in report:
        t = report["trivial"]
        text += (
            f"\n## Trivial row\n\nThe best constant prediction (from the train labels): {t['majority_surface']} "
            "everywhere (the train split's majority surface) and every object class everywhere, with constant "
            "scores (the AP of a constant is the class's positive rate on the test split).\n\n" + markdown_table(t)
        )
    if baselines:
        runs = headline_runs(report, baselines)
        text += (
            "\n## This run and its baselines\n\n"
            + "Each run's steps: "
            + ", ".join(f"{k} {r['steps']}" for k, r in _labelled(report, baselines).items())
            + "\n\nAverage precision:\n\n"
            + comparison_table(runs, "ap")
            + "\nRecall (paper protocol):\n\n"
            + comparison_table(runs)
        )
    return text


def save_figure(fig, path: Path, dpi: int = 120) -> None:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=dpi)


def load_predictions(pred_dir: Path, limit: int | None = None) -> list[tuple[str, dict]]:
    files = sorted(Path(pred_dir).glob("*.npz"))[:limit]
    out = []
    for p in files:
        try:
            with np.load(p, allow_pickle=False) as z:
                out.append((p.stem, {k: z[k] for k in z.files}))
        except (OSError, ValueError) as e:
            raise InputError(p, f"not a readable prediction file: {e}") from None
    return out


def render_figures(
    run: Path, report: dict, baselines: list[dict] = (), tiles: int = 4, tsne_per_class: int = 150, seed: int = 0
) -> list[Path]:
    """Write figures/*.png of a run from its predictions/ and cached test features."""
    files = FinetuneRun(Path(run))
    fig_dir = files.figures
    written = []

    def save(fig, name):
        save_figure(fig, fig_dir / name)
        written.append(fig_dir / name)

    save(figures.class_bars(headline_runs(report, list(baselines)), "ap"), "ap.png")
    save(figures.class_bars(_labelled(report, list(baselines))), "recall.png")
    preds = load_predictions(files.predictions)
    shown = preds[:tiles]
    save(
        figures.raster_comparison(
            [p for _, p in shown], [k for k, _ in shown], "prediction (objects at calibrated thresholds)"
        ),
        "rasters.png",
    )

    feat_dir = files.root / report.get("features", f"{files.features.name}/{report['split']}")
    cached = [load_cached(feat_dir / f"{k}.npz") for k, _ in preds if (feat_dir / f"{k}.npz").is_file()]
    if cached:
        maps = [(c.features.astype(np.float32), c.valid) for c in cached[:tiles]]
        save(figures.neural_map_pca(maps, [c.key for c in cached[:tiles]], seed), "neural_maps.png")
        by_key = dict(preds)
        labelled = []
        for c in cached:
            p = by_key[c.key]
            ids = figures.cell_classes(np.where(p["valid"], p["gt_surface"], 255), p["gt_objects"])
            labelled.append((c.features, np.where(p["valid_objects"], ids, -1)))
        save(figures.tsne_figure(*figures.tsne_points(labelled, tsne_per_class, seed), seed), "tsne.png")
    return written


def write_report(run: Path, report: dict, baselines: list[dict] = (), **figure_kw) -> None:
    """Figures, then report.md, then report.json (atomic files). ``baselines``: other runs' reports shown
    beside this one (e.g. the random-init control and the scratch baseline)."""
    files = FinetuneRun(Path(run))
    render_figures(files.root, report, list(baselines), **figure_kw)
    write_text(files.report_markdown, report_markdown(report, list(baselines)))
    write_json(files.report_file, report)


def sweep_markdown(rows: list[dict]) -> str:
    """The sweep table (in %): every run and each fraction's trivial row, by mean AP, calibrated mean F1,
    mean recall and mean IoU."""
    lines = [
        "| mode | fraction | labelled tiles | mean AP | calibrated mean F1 | mean recall | mean IoU |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for r in sorted(rows, key=lambda r: (r["fraction"], r["mode"] == "trivial", r["mode"])):
        lines.append(
            f"| {r['mode']} | {r['fraction']:g} | {r['num_train_tiles']} | {_fmt(r.get('mean_ap'))} "
            f"| {_fmt(r.get('calibrated_mean_f1'))} | {_fmt(r['mean_recall'])} | {_fmt(r['mean_iou'])} |"
        )
    return "# Label efficiency sweep\n\n" + "\n".join(lines) + "\n"


def write_sweep_report(out: Path, rows: list[dict]) -> None:
    """A sweep folder's label-efficiency figures (mean recall, mean AP, calibrated mean F1) and sweep.md."""
    folder = FinetuneSweep(Path(out))
    for metric, suffix in (("mean_recall", ""), ("mean_ap", "_ap"), ("calibrated_mean_f1", "_f1")):
        save_figure(figures.label_efficiency(rows, metric), folder.figures / f"label_efficiency{suffix}.png")
    write_text(folder.sweep_markdown, sweep_markdown(rows))


def rebuild_sweep(run_dir: Path) -> list[dict]:
    """Rebuild a sweep folder's sweep.md and label-efficiency figure from its sub-runs' report.json files;
    returns the rows (sweep.json's, with the sub-runs' current numbers)."""
    folder = FinetuneSweep(Path(run_dir))
    sweep = read_json(folder.sweep_file)
    rows = []
    for r in sweep.get("rows", []):
        rep = folder.run(r["run"]).report()
        rows.append(asdict(sweep_row(rep, r["run"], trivial=r["mode"] == "trivial")))
    write_sweep_report(folder.root, rows)
    return rows


def rebuild(
    run_dir: Path, baselines: list[Path] = (), tiles: int = 4, tsne_per_class: int = 150, seed: int = 0
) -> dict:
    """Rebuild a fine-tuning run's figures, report.md and report.json from its saved outputs; returns the report.

    The metrics are recomputed from predictions/*.npz alone (objects and their instances at head.json's
    thresholds; the trivial row from its recorded majority surface); report.json keeps its run information and
    gets the recomputed numbers (a note is printed when they differ; a report of an older version gains
    ``objects_within`` and the current version). ``baselines``: other run folders shown beside
    this one. A sweep folder (sweep.json, no report.json) gets its table and figure rebuilt instead
    (:func:`rebuild_sweep`), and the result is ``{"sweep": rows}``.
    """
    run = FinetuneRun(Path(run_dir))
    if FinetuneSweep(run.root).complete and not run.complete:
        return {"sweep": rebuild_sweep(run.root)}
    old = run.report()
    if old.get("format") != REPORT_FORMAT:
        raise InputError(run.report_file, "not a snapseg fine-tuning report")
    thresholds = read_thresholds(read_json(run.head_file), run.head_file)
    majority = old.get("trivial", {}).get("majority_surface")
    metrics, n, trivial = metrics_from_predictions(
        run.predictions, thresholds, None if majority is None else SURFACE_CLASSES.index(majority)
    )
    report = {**old, **build_report(metrics, trivial, num_test_tiles=n)}
    keys = ("classes", "calibrated", "objects_within", "trivial", "mean_recall", "num_test_tiles")
    if any(old.get(k) != report.get(k) for k in keys):
        print("note: report.json differed from its predictions; rewritten from predictions/")
    reports = [FinetuneRun(Path(b)).report() for b in baselines]
    write_report(run.root, report, reports, tiles=tiles, tsne_per_class=tsne_per_class, seed=seed)
    return report
