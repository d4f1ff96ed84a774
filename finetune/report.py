"""Writing a run's report: figures/*.png, report.md (tables) and report.json (written last: a run folder
without report.json is incomplete). Everything is rebuilt from files in the run folder, so
`snapseg report` (:func:`rebuild`) and `snapseg finetune` share this code.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from snapseg.atomic import atomic_path, read_json, write_json, write_text
from snapseg.classes import CLASSES
from snapseg.errors import InputError


def _fmt(v, pct: bool = True) -> str:
    if v is None:
        return "n/a"
    return f"{100 * v:.1f}" if pct else str(v)


def markdown_table(report: dict) -> str:
    """Per-class table of one report (percentages; n/a = no support / nothing predicted)."""
    lines = ["| class | kind | recall | precision | IoU | support |", "|---|---|---:|---:|---:|---:|"]
    for name in CLASSES:
        c = report["classes"][name]
        lines.append(
            f"| {name} | {c['kind']} | {_fmt(c['recall'])} | {_fmt(c['precision'])} | {_fmt(c['iou'])} "
            f"| {c['support']} |"
        )
    lines.append(
        f"| **mean** (classes with support) | | {_fmt(report['mean_recall'])} | | {_fmt(report['mean_iou'])} | |"
    )
    for kind in ("surface", "object"):
        g = report[kind]
        lines.append(f"| mean {kind}s | | {_fmt(g['mean_recall'])} | | {_fmt(g['mean_iou'])} | |")
    return "\n".join(lines) + "\n"


def comparison_table(reports: dict[str, dict], metric: str = "recall") -> str:
    """Per-class ``metric`` side by side for several labelled reports."""
    labels = list(reports)
    lines = ["| class | " + " | ".join(labels) + " |", "|---|" + "---:|" * len(labels)]
    for name in CLASSES:
        lines.append(f"| {name} | " + " | ".join(_fmt(r["classes"][name][metric]) for r in reports.values()) + " |")
    lines.append("| **mean** | " + " | ".join(_fmt(r[f"mean_{metric}"]) for r in reports.values()) + " |")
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


def report_markdown(report: dict, baselines: list[dict] = ()) -> str:
    head = (
        f"# Semantic fine-tuning report ({report['mode']})\n\n"
        f"- data: `{report['data']}`, test split `{report['split']}` ({report['num_test_tiles']} tiles)\n"
        f"- mapper: `{report['mapper']}` ({report.get('mapper_weights', 'pretrained')} weights); head trained on "
        f"{report['num_train_tiles']} of {report['num_labelled_train_tiles']} labelled train tiles (fraction "
        f"{report['train_fraction']:g}), {report['steps']} steps, kept step {report['best_step']}\n"
        f"- metrics in %: {report['aggregation']}\n\n"
    )
    text = head + markdown_table(report)
    if baselines:
        text += (
            "\n## Recall: this run and its baselines\n\n"
            + "Each run's steps: "
            + ", ".join(f"{k} {r['steps']}" for k, r in _labelled(report, baselines).items())
            + "\n\n"
            + comparison_table(_labelled(report, baselines))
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
    run: Path, report: dict, baselines: list[dict] = (), tiles: int = 3, tsne_per_class: int = 150, seed: int = 0
) -> list[Path]:
    """Write figures/*.png of a run from its predictions/ and cached test features."""
    from . import figures
    from .features import load_cached

    run = Path(run)
    fig_dir = run / "figures"
    written = []

    def save(fig, name):
        save_figure(fig, fig_dir / name)
        written.append(fig_dir / name)

    save(figures.recall_bars(_labelled(report, list(baselines))), "recall.png")
    preds = load_predictions(run / "predictions")
    shown = preds[:tiles]
    save(figures.raster_comparison([p for _, p in shown], [k for k, _ in shown]), "rasters.png")

    feat_dir = run / report.get("features", f"features/{report['split']}")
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
    run = Path(run)
    render_figures(run, report, list(baselines), **figure_kw)
    write_text(run / "report.md", report_markdown(report, list(baselines)))
    write_json(run / "report.json", report)


def sweep_markdown(rows: list[dict]) -> str:
    lines = ["| mode | fraction | labelled tiles | mean recall | mean IoU |", "|---|---:|---:|---:|---:|"]
    for r in sorted(rows, key=lambda r: (r["mode"], r["fraction"])):
        lines.append(
            f"| {r['mode']} | {r['fraction']:g} | {r['num_train_tiles']} | {_fmt(r['mean_recall'])} "
            f"| {_fmt(r['mean_iou'])} |"
        )
    return "# Label efficiency sweep\n\n" + "\n".join(lines) + "\n"


def write_sweep_report(out: Path, rows: list[dict]) -> None:
    from .figures import label_efficiency

    out = Path(out)
    save_figure(label_efficiency(rows), out / "figures" / "label_efficiency.png")
    write_text(out / "sweep.md", sweep_markdown(rows))


def rebuild_sweep(run_dir: Path) -> list[dict]:
    """Rebuild a sweep folder's sweep.md and label-efficiency figure from its sub-runs' report.json files;
    returns the rows (sweep.json's, with the sub-runs' current numbers)."""
    run_dir = Path(run_dir)
    sweep = read_json(run_dir / "sweep.json")
    rows = []
    for r in sweep.get("rows", []):
        rep = read_json(run_dir / r["run"] / "report.json")
        rows.append(
            {
                **r,
                "mean_recall": rep["mean_recall"],
                "mean_iou": rep["mean_iou"],
                "recall": {k: v["recall"] for k, v in rep["classes"].items()},
            }
        )
    write_sweep_report(run_dir, rows)
    return rows


def rebuild(
    run_dir: Path, baselines: list[Path] = (), tiles: int = 3, tsne_per_class: int = 150, seed: int = 0
) -> dict:
    """Rebuild a fine-tuning run's figures, report.md and report.json from its saved outputs; returns the report.

    The metrics are recomputed from predictions/*.npz alone; report.json keeps its run information and gets
    the recomputed numbers (a note is printed when they differ). ``baselines``: other run folders shown beside
    this one. A sweep folder (sweep.json, no report.json) gets its table and figure rebuilt instead
    (:func:`rebuild_sweep`), and the result is ``{"sweep": rows}``.
    """
    from .metrics import AGGREGATION
    from .pipeline import metrics_from_predictions

    run_dir = Path(run_dir)
    if (run_dir / "sweep.json").is_file() and not (run_dir / "report.json").is_file():
        return {"sweep": rebuild_sweep(run_dir)}
    old = read_json(run_dir / "report.json")
    if old.get("format") != "snapseg.finetune.report":
        raise InputError(run_dir / "report.json", "not a snapseg fine-tuning report")
    metrics, n = metrics_from_predictions(run_dir / "predictions")
    report = {**old, "aggregation": AGGREGATION, "num_test_tiles": n, **metrics.compute()}
    if any(old.get(k) != report[k] for k in ("classes", "mean_recall", "mean_iou", "num_test_tiles")):
        print("note: report.json differed from its predictions; rewritten from predictions/")
    reports = [read_json(Path(b) / "report.json") for b in baselines]
    write_report(run_dir, report, reports, tiles=tiles, tsne_per_class=tsne_per_class, seed=seed)
    return report
