"""The output folder of `snapseg localize` (see localize.cli for its files), written through its contract
:class:`snapseg.data.outputs.LocalizeRun`: records as CSV, poses in the dataset's CRS, summaries, figures."""

from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path

import numpy as np

from snapseg.data.outputs import LocalizeRun
from snapseg.infra.atomic import atomic_dir

from . import figures as figs
from .metrics import AUC_THRESHOLDS, threshold_key
from .records import QueryRecord


def records_csv(records: list[QueryRecord]) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(QueryRecord.__dataclass_fields__), lineterminator="\n")
    w.writeheader()
    for r in records:
        w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.to_row().items()})
    return buf.getvalue()


def poses_crs_csv(records: list[QueryRecord], reader) -> str:
    """Predicted and GT poses of every record in the dataset's CRS (tile frame -> local -> CRS)."""
    g = reader.georef
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(
        [
            "query",
            "solver",
            "modality",
            "mapper",
            "easting",
            "northing",
            "heading_deg",
            "gt_easting",
            "gt_northing",
            "gt_heading_deg",
        ]
    )
    for r in records:
        tile = reader.segment(r.segment).tile(r.tile).tile
        row = [r.query, r.solver, r.modality, r.mapper]
        for x, y, yaw_deg in ((r.pred_x, r.pred_y, r.pred_yaw_deg), (r.gt_x, r.gt_y, r.gt_yaw_deg)):
            e, n = g.to_crs(tile.tile_to_world(np.array([[x, y]], np.float64)))[0]
            heading = (90.0 - (yaw_deg + math.degrees(tile.yaw))) % 360.0  # CCW from east -> CW from north
            row += [f"{e:.3f}", f"{n:.3f}", f"{heading:.3f}"]
        w.writerow(row)
    return buf.getvalue()


def json_text(d: dict) -> str:
    return json.dumps(d, indent=2, sort_keys=True) + "\n"


def write_outputs(
    out: Path,
    reader,
    records: list[QueryRecord],
    by_name: dict[str, list[QueryRecord]],
    summaries: dict,
    maps: dict,
    first: str,
    figures: bool,
    settings_yaml: str,
) -> LocalizeRun:
    """The output folder, built whole and swapped in (see localize.cli for its files); returns its contract."""
    with atomic_dir(out) as tmp:
        run = LocalizeRun(tmp)
        run.settings_file.write_text(settings_yaml)
        run.errors_file.write_text(records_csv(records))
        run.summary_file.write_text(json_text(summaries))
        if reader.georef.crs is not None:
            run.poses_crs_file.write_text(poses_crs_csv(records, reader))
        for k, recs in by_name.items():
            variant = run.variant(k)
            variant.root.mkdir()
            variant.errors_file.write_text(records_csv(recs))
            variant.summary_file.write_text(json_text(summaries[k]))
        if figures:
            write_figures(run.figures, by_name, maps, first)
    return LocalizeRun(Path(out))


def write_figures(folder: Path, by_name: dict[str, list[QueryRecord]], maps: dict, first: str) -> None:
    """figures/: the joint recall curves of every summary key, and each kept map with up to 8 of its queries
    localized by the ``first`` key."""
    folder.mkdir()
    errs = {k: (np.array([r.err_m for r in v]), np.array([r.err_deg for r in v])) for k, v in by_name.items()}
    for m, d in AUC_THRESHOLDS:
        figs.recall_figure(errs, m, d).savefig(folder / f"recall_{threshold_key(m, d)}.png", dpi=120)
    for (seg, tile), nmap in maps.items():
        recs = [r for r in by_name.get(first, []) if r.segment == seg and r.tile == tile][:8]
        figs.map_figure(nmap, recs, f"{seg}/{tile}: {first}, GT green, predicted red").savefig(
            folder / f"map_{seg}_{tile}.png", dpi=110
        )
