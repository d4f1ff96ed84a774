"""Scoring saved predictions: the metrics of a predictions folder, the trivial row, the report.json document
and the sweep's row of a report. Everything here reads arrays or reports, never a model, so that
`snapseg report` (:mod:`finetune.report`) rebuilds a run's numbers from its files alone.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from snapseg.geo.tiles import Tile
from snapseg.infra.errors import InputError

from .datamodule import CachedTileDataset
from .metrics import AGGREGATION, SemanticMetrics, headline, trivial_metrics
from .thresholds import ObjectThresholds

REPORT_FORMAT = "snapseg.finetune.report"
REPORT_VERSION = 3  # 2: average precision, calibrated object thresholds, the trivial row; 3: objects_within
PREDICTION_KEYS = (
    "surface",
    "surface_probs",
    "object_probs",
    "gt_surface",
    "gt_objects",
    "valid",
    "valid_objects",
    "tile",
)


def read_prediction(p: Path) -> dict[str, np.ndarray]:
    """The arrays of one prediction file; InputError if unreadable or written before probabilities were saved."""
    try:
        with np.load(p, allow_pickle=False) as z:
            missing = [k for k in PREDICTION_KEYS if k not in z.files]
            if missing:
                raise InputError(
                    p,
                    f"prediction file lacks {', '.join(missing)} (written before scores were saved): rerun "
                    "`snapseg finetune` with the same options to rewrite the predictions",
                )
            return {k: z[k] for k in z.files}
    except (OSError, ValueError, KeyError) as e:
        raise InputError(p, f"not a readable prediction file: {e}") from None


def metrics_from_predictions(
    pred_dir: Path, thresholds: ObjectThresholds | None = None, majority_surface: int | None = None
) -> tuple[SemanticMetrics, int, dict | None]:
    """Re-accumulate the metrics from a predictions folder alone -> (metrics with objects at ``thresholds``, their
    instances matched in each file's ``tile``, number of tiles, the trivial row of ``majority_surface`` on the same
    GT, or None without it)."""
    files = sorted(Path(pred_dir).glob("*.npz"))
    if not files:
        raise InputError(pred_dir, "no prediction files (*.npz) here")
    metrics = SemanticMetrics(thresholds)
    gts = []
    for p in files:
        z = read_prediction(p)
        try:
            tile = Tile.from_array(z["tile"])
        except (TypeError, ValueError) as e:
            raise InputError(p, f"not a tile [cx, cy, yaw, L, W, cell]: {e}") from None
        metrics.update(
            z["surface"],
            z["surface_probs"],
            z["gt_surface"],
            z["valid"],
            z["object_probs"],
            z["gt_objects"],
            z["valid_objects"],
            tile,
        )
        gts.append((z["gt_surface"], z["valid"], z["gt_objects"], z["valid_objects"], tile))
    trivial = None if majority_surface is None else trivial_metrics(gts, majority_surface)
    return metrics, len(files), trivial


def trivial_row(test: CachedTileDataset, majority_surface: int) -> dict:
    """The trivial row (:func:`finetune.metrics.trivial_metrics`) on a test set's GT."""
    gts = []
    for t in test.tiles:
        valid, valid_objects = t.scored()
        gts.append((t.surface, valid, t.objects, valid_objects, t.tile))
    return trivial_metrics(gts, majority_surface)


def build_report(metrics: SemanticMetrics, trivial: dict | None = None, **info) -> dict:
    """The report.json document: info fields, the metric summary (all 10 classes; ``objects_within`` when the
    metrics were given tiles), its ``headline`` (mean AP, calibrated mean F1, mean recall, object F1 @ 1 m) and
    the ``trivial`` row (:func:`finetune.metrics.trivial_metrics`, with
    its own headline) when given."""
    m = metrics.compute()
    report = {"format": REPORT_FORMAT, "version": REPORT_VERSION, "aggregation": AGGREGATION, **info, **m}
    report["headline"] = headline(m)
    if trivial is not None:
        report["trivial"] = {**trivial, "headline": headline(trivial)}
    return report


@dataclass
class SweepRow:
    """One sweep run (or, mode "trivial", the trivial row of a fraction): its headline numbers and per-class
    recall and AP."""

    mode: str
    fraction: float
    num_train_tiles: int
    mean_recall: float | None
    mean_iou: float | None
    mean_ap: float | None = None
    calibrated_mean_f1: float | None = None
    recall: dict[str, float | None] = field(default_factory=dict)
    ap: dict[str, float | None] = field(default_factory=dict)
    run: str = ""


def sweep_row(report: dict, run: str, trivial: bool = False) -> SweepRow:
    """The row of a run's report.json (``trivial``: of the report's trivial row instead)."""
    m = report["trivial"] if trivial else report
    return SweepRow(
        "trivial" if trivial else report["mode"],
        report["train_fraction"],
        report["num_train_tiles"],
        m["mean_recall"],
        m["mean_iou"],
        m.get("mean_ap"),
        (m.get("calibrated") or {}).get("mean_f1"),
        {k: v["recall"] for k, v in m["classes"].items()},
        {k: v.get("ap") for k, v in m["classes"].items()},
        run,
    )
