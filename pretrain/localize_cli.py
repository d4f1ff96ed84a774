"""`snapseg localize`: evaluate single-image localization of a split's queries with a trained mapper.

OUT/ (replaced atomically as a whole):
  errors.csv                    one row per (query, solver, modality, mapper) (columns: pretrain.localize.QueryRecord)
  summary.json                  {"<solver>-<modality>": summary, ...}, with --random-control also
                                "random-<solver>-<modality>" (frozen random-init mapper, first solver and
                                modality), and "chance" (poses
                                drawn uniformly on the tile: expected recall and AUC)
  <solver>-<modality>/summary.json   {"queries", "seconds_per_query", "recall", "auc", "splits"} (percent)
  <solver>-<modality>/errors.csv     that variant's rows
  poses_crs.csv                 only for a georeferenced dataset (dataset.json "crs"): every row's predicted
                                and ground-truth pose as easting, northing (CRS metres) and heading (degrees
                                clockwise from grid north)
  figures/recall_<auc key>.png  joint recall curves of every solver/modality
  figures/map_<segment>_<tile>.png   queries drawn over the PCA-to-RGB neural map (GT and predictions)
"""

from __future__ import annotations

import argparse
import csv
from dataclasses import replace
import io
import json
import math
from pathlib import Path

import numpy as np

from snapseg.errors import InputError

from .localize import SOLVERS, VARIANTS, EvalPlan, QueryRecord, SolverConfig
from .metrics import AUC_THRESHOLDS, recall_curve, summarize, threshold_key


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", type=Path, required=True, help="dataset folder")
    p.add_argument("--mapper", type=Path, required=True, help="pretraining run folder (or its mapper.json)")
    p.add_argument("--out", type=Path, required=True, help="output folder (replaced)")
    p.add_argument("--solver", default="ransac", help=f"comma-separated solvers from {','.join(SOLVERS)}")
    p.add_argument("--modalities", default="multi,streetview,aerial",
                   help=f"comma-separated map variants from {','.join(VARIANTS)}")
    p.add_argument("--split", default="test", help="dataset split whose queries are evaluated")
    p.add_argument("--num-poses", type=int, default=20_000, help="RANSAC hypotheses per query")
    p.add_argument("--retries", type=int, default=8, help="minimal sets per hypothesis (most rigid kept)")
    p.add_argument("--num-rotations", type=int, default=360, help="voting yaw bins over 360 deg")
    p.add_argument("--no-refine", action="store_true", help="skip the local grid refinement")
    p.add_argument("--coarse-to-fine", action="store_true",
                   help="refine on a 4x coarser grid first, then locally (same final lattice, ~40x fewer poses)")
    p.add_argument("--refine-range", type=float, nargs=2, default=(4.0, 5.0), metavar=("M", "DEG"),
                   help="refinement half-ranges (metres, degrees)")
    p.add_argument("--refine-step", type=float, nargs=2, default=(0.2, 0.25), metavar=("M", "DEG"),
                   help="refinement steps (metres, degrees)")
    p.add_argument("--mask-out-of-map", action="store_true",
                   help="score query points off the map or on invalid cells as 0 (default: border value)")
    p.add_argument("--log-temperature", type=float, default=None,
                   help="sampling log inverse temperature (default: the run's trained value, else 2.0)")
    p.add_argument("--map-views", type=int, default=None, help="map views per tile (default: the run's, else 20)")
    p.add_argument("--view-margin", type=float, default=None,
                   help="metres around a tile where map views may stand (default: the run's, else 16)")
    p.add_argument("--max-queries", type=int, default=None, help="evaluate an evenly spread subset")
    p.add_argument("--random-control", action="store_true",
                   help="also localize with a frozen mapper of the run's config and fresh weights (seed --seed), "
                        "first solver and first modality only: row random-<solver>-<modality>")
    p.add_argument("--chance-draws", type=int, default=1000,
                   help="poses drawn uniformly on the tile per query for the chance-level row 'chance' (0: none)")
    p.add_argument("--figures", type=int, default=3, help="maps drawn with their queries (0: none)")
    p.add_argument("--device", default="auto", help="torch device (auto: cuda if available)")
    p.add_argument("--seed", type=int, default=0, help="RANSAC sampling seed")


def _csv_list(value: str, allowed, flag: str) -> list[str]:
    items = [v.strip() for v in value.split(",") if v.strip()]
    bad = [v for v in items if v not in allowed]
    if bad or not items:
        raise InputError(None, f"{flag}: unknown value(s) {bad or value!r}; choose from {','.join(allowed)}")
    return list(dict.fromkeys(items))


def run_settings(run: Path) -> dict:
    """map_views, view_margin, clip_negative_scores and the trained log temperature of a pretraining run
    (RUN/pretrain.json and RUN/objective.json, written next to the mapper by `snapseg pretrain`)."""
    run = run if run.is_dir() else run.parent
    out: dict = {}
    for name in ("pretrain.json", "objective.json"):
        path = run / name
        if not path.is_file():
            continue
        try:
            d = json.loads(path.read_text())
        except json.JSONDecodeError as e:
            raise InputError(path, f"not valid JSON: {e.msg}") from None
        out.update({k: d[k] for k in ("map_views", "view_margin", "min_view_overlap", "clip_negative_scores",
                                      "mask_invalid_cells") if k in d})
        for key in ("init_log_temperature", "log_temperature"):
            if key in d:
                out["log_temperature"], out["log_temperature_source"] = float(d[key]), str(path)
        if "init_log_temperature" in d:
            out["init_log_temperature"] = float(d["init_log_temperature"])
    return out


def _records_csv(records: list[QueryRecord]) -> str:
    buf = io.StringIO()
    fields = list(QueryRecord.__dataclass_fields__)
    w = csv.DictWriter(buf, fieldnames=fields, lineterminator="\n")
    w.writeheader()
    for r in records:
        w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.to_row().items()})
    return buf.getvalue()


def _poses_crs_csv(records: list[QueryRecord], reader) -> str:
    """Predicted and GT poses of every record in the dataset's CRS (tile frame -> local -> CRS)."""
    g = reader.georef
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["query", "solver", "modality", "mapper", "easting", "northing", "heading_deg",
                "gt_easting", "gt_northing", "gt_heading_deg"])
    for r in records:
        tile = reader.segment(r.segment).tile(r.tile).tile
        row = [r.query, r.solver, r.modality, r.mapper]
        for x, y, yaw_deg in ((r.pred_x, r.pred_y, r.pred_yaw_deg), (r.gt_x, r.gt_y, r.gt_yaw_deg)):
            e, n = g.to_crs(tile.tile_to_world(np.array([[x, y]], np.float64)))[0]
            heading = (90.0 - (yaw_deg + math.degrees(tile.yaw))) % 360.0  # CCW from east -> CW from north
            row += [f"{e:.3f}", f"{n:.3f}", f"{heading:.3f}"]
        w.writerow(row)
    return buf.getvalue()


def variant_summary(records: list[QueryRecord]) -> dict:
    a = lambda k: np.array([getattr(r, k) for r in records], np.float64)  # noqa: E731
    return summarize(a("err_m"), a("err_deg"), a("closest_view_m"), a("closest_view_deg"), a("seconds"))


# --- figures (each returns a matplotlib Figure; the caller saves it) ----------------------------
def recall_figure(errors: dict[str, tuple[np.ndarray, np.ndarray]], max_m: float, max_deg: float):
    """Joint recall (%) vs the (scaled) thresholds, one curve per solver/modality name."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(5.5, 4), layout="constrained")
    ax = fig.add_subplot()
    for name, (dt, dr) in errors.items():
        s, r = recall_curve(dt, dr, max_m, max_deg, steps=201)
        ax.plot(s * max_m, r, label=name)
    ax.set_xlabel(f"position threshold (m); rotation threshold = {max_deg / max_m:g} deg per m")
    ax.set_ylabel("recall (%)")
    ax.set_xlim(0, max_m)
    ax.set_ylim(0, 100)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return fig


def pca_rgb(features, valid) -> np.ndarray:
    """(C, rows, cols) features + (rows, cols) validity -> (rows, cols, 3) float RGB in [0, 1] (PCA)."""
    from sklearn.decomposition import PCA

    f = np.asarray(features, np.float32)
    v = np.asarray(valid, bool)
    rgb = np.zeros((*v.shape, 3), np.float32)
    x = f.reshape(f.shape[0], -1).T[v.reshape(-1)]
    if len(x) >= 3:
        y = PCA(n_components=3, random_state=0).fit_transform(x)
        lo, hi = np.percentile(y, 2, 0), np.percentile(y, 98, 0)
        rgb[v] = np.clip((y - lo) / np.maximum(hi - lo, 1e-6), 0, 1)
    return rgb


def map_figure(nmap, records: list[QueryRecord], title: str = ""):
    """A neural map (PCA-to-RGB, tile frame) with each query's GT (green) and predicted (red) camera
    position and heading (the optical axis, +y of the query gravity frame)."""
    from matplotlib.figure import Figure

    tile = nmap.tile
    rgb = pca_rgb(nmap.features.detach().cpu().numpy(), nmap.valid.cpu().numpy())
    aspect = tile.width / tile.length
    fig = Figure(figsize=(10, max(2.5, 10 * aspect + 0.8)), layout="constrained")
    ax = fig.add_subplot()
    ax.imshow(rgb, origin="lower", extent=(-tile.length / 2, tile.length / 2, -tile.width / 2, tile.width / 2))
    arrow = 0.08 * tile.length
    for r in records:
        for x, y, yaw, color in ((r.gt_x, r.gt_y, r.gt_yaw_deg, "lime"), (r.pred_x, r.pred_y, r.pred_yaw_deg, "red")):
            a = math.radians(yaw)
            dx, dy = -math.sin(a) * arrow, math.cos(a) * arrow  # R(yaw) @ (0, 1)
            ax.annotate("", xy=(x + dx, y + dy), xytext=(x, y),
                        arrowprops=dict(arrowstyle="->", color=color, lw=1.5))
            ax.plot([x], [y], "o", color=color, ms=3)
        ax.plot([r.gt_x, r.pred_x], [r.gt_y, r.pred_y], "-", color="white", lw=0.5)
    ax.set_xlim(-tile.length / 2 - arrow, tile.length / 2 + arrow)
    ax.set_ylim(-tile.width / 2 - arrow, tile.width / 2 + arrow)
    ax.set_aspect("equal")
    ax.set_xlabel("tile x (m)")
    ax.set_ylabel("tile y (m)")
    ax.set_title(title or "GT (green) and predicted (red) query poses", fontsize=9)
    return fig


def run(args: argparse.Namespace) -> int:
    import torch
    from tqdm.auto import tqdm

    from snapseg.atomic import atomic_dir
    from snapseg.dataset import DatasetReader
    from snapseg.model import NeuralMapper

    from .localize import chance_errors, evaluate, select_queries

    solvers = _csv_list(args.solver, SOLVERS, "--solver")
    variants = _csv_list(args.modalities, tuple(VARIANTS), "--modalities")
    reader = DatasetReader(args.data)
    if args.split not in reader.splits:
        raise InputError(args.data / "dataset.json", f"no split {args.split!r} (has {sorted(reader.splits)})")
    device = torch.device("cuda" if args.device == "auto" and torch.cuda.is_available() else
                          ("cpu" if args.device == "auto" else args.device))
    mapper = NeuralMapper.load(args.mapper).to(device).eval()
    have = set(mapper.config.modalities)
    for v in variants:
        if not set(VARIANTS[v]) <= have:
            raise InputError(args.mapper, f"modality variant {v!r} needs {list(VARIANTS[v])} but the mapper was "
                                          f"trained with {sorted(have)}")
    settings = run_settings(args.mapper)
    log_t = args.log_temperature if args.log_temperature is not None else settings.get("log_temperature", 2.0)
    print(f"sampling log temperature {log_t:.3f} ({'--log-temperature' if args.log_temperature is not None else settings.get('log_temperature_source', 'default')})")
    try:
        configs = [SolverConfig(s, num_poses=args.num_poses, retries=args.retries, log_temperature=log_t,
                                num_rotations=args.num_rotations, refine=not args.no_refine,
                                coarse_to_fine=args.coarse_to_fine,
                                xy_range=args.refine_range[0], deg_range=args.refine_range[1],
                                xy_step=args.refine_step[0], deg_step=args.refine_step[1],
                                mask_out_of_map=args.mask_out_of_map, seed=args.seed,
                                clip_negative_scores=bool(settings.get("clip_negative_scores", True)),
                                mask_invalid_cells=bool(settings.get("mask_invalid_cells", True))) for s in solvers]
    except ValueError as e:
        raise InputError(None, str(e)) from None
    plan = EvalPlan(configs, variants, args.split,
                    args.map_views if args.map_views is not None else int(settings.get("map_views", 20)),
                    args.view_margin if args.view_margin is not None else float(settings.get("view_margin", 16.0)),
                    float(settings.get("min_view_overlap", 0.0)), args.max_queries)
    n = len(select_queries(reader, plan.split, plan.max_queries))
    if n == 0:
        raise InputError(args.data / "queries.jsonl", f"no query of a {args.split!r}-split segment")
    kept: dict[tuple[str, str], object] = {}

    def keep_map(seg: str, tile: str, variant: str, nmap) -> None:
        if variant == variants[0] and len(kept) < args.figures:
            kept[(seg, tile)] = nmap

    records: list[QueryRecord] = []
    with tqdm(total=n, desc="localize", unit="query") as bar:
        records.extend(evaluate(reader, mapper, plan, progress=bar.update, on_map=keep_map))
    if not records:
        raise InputError(args.data, "no query could be evaluated (missing modalities for every variant)")
    if args.random_control:  # the same solver on a frozen, freshly initialised mapper: what training added
        fresh = NeuralMapper.fresh(mapper.config, args.seed).to(device).eval()
        untrained = replace(configs[0], log_temperature=settings.get("init_log_temperature", 2.0))
        with tqdm(total=n, desc="localize (random-init control)", unit="query") as bar:
            records.extend(evaluate(reader, fresh, replace(plan, solvers=[untrained], variants=variants[:1]),
                                    progress=bar.update, mapper_name="random"))

    by_name: dict[str, list[QueryRecord]] = {}
    for r in records:
        by_name.setdefault(r.name, []).append(r)
    summaries = {k: variant_summary(v) for k, v in by_name.items()}
    if args.chance_draws > 0:
        first = next(iter(by_name.values()))
        tiles = {(r.segment, r.tile): reader.segment(r.segment).tile(r.tile).tile for r in first}
        c = chance_errors(first, tiles, args.chance_draws, args.seed)
        summaries["chance"] = summarize(c["err_m"], c["err_deg"], c["closest_view_m"], c["closest_view_deg"],
                                        c["seconds"])
        summaries["chance"]["queries"] = len({r.query for r in first})
    with atomic_dir(args.out) as tmp:
        (tmp / "errors.csv").write_text(_records_csv(records))
        (tmp / "summary.json").write_text(json.dumps(summaries, indent=2, sort_keys=True) + "\n")
        if reader.georef.crs is not None:
            (tmp / "poses_crs.csv").write_text(_poses_crs_csv(records, reader))
        for k, recs in by_name.items():
            (tmp / k).mkdir()
            (tmp / k / "errors.csv").write_text(_records_csv(recs))
            (tmp / k / "summary.json").write_text(json.dumps(summaries[k], indent=2, sort_keys=True) + "\n")
        if args.figures > 0:
            (tmp / "figures").mkdir()
            errs = {k: (np.array([r.err_m for r in v]), np.array([r.err_deg for r in v])) for k, v in by_name.items()}
            for m, d in AUC_THRESHOLDS:
                recall_figure(errs, m, d).savefig(tmp / "figures" / f"recall_{threshold_key(m, d)}.png", dpi=120)
            first = f"{configs[0].solver}-{variants[0]}"
            for (seg, tile), nmap in kept.items():
                recs = [r for r in by_name.get(first, []) if r.segment == seg and r.tile == tile][:8]
                map_figure(nmap, recs, f"{seg}/{tile}: {first}, GT green, predicted red").savefig(
                    tmp / "figures" / f"map_{seg}_{tile}.png", dpi=110)
    for k, s in summaries.items():
        r, a = s["recall"], s["auc"]
        print(f"{k}: {s['queries']} queries, {s['seconds_per_query']:.2f} s/query, recall "
              + ", ".join(f"{t} {_fmt(v)}" for t, v in r.items()) + "; AUC " + ", ".join(f"{t} {_fmt(v)}" for t, v in a.items()))
    print(f"results written to {args.out}")
    return 0


def _fmt(v: float | None) -> str:
    return "n/a" if v is None else f"{v:.1f}%"
