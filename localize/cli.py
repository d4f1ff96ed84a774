"""`snapseg localize`: evaluate single-image localization of a split's queries with a trained mapper.

OUT/ (written whole, then swapped in; an existing OUT is replaced only with --overwrite):
  localize.yaml                 the resolved settings (LocalizeConfig, preset_name: the --preset; accepted back
                                by --config)
  errors.csv                    one row per (query, solver, modality, mapper) (columns: localize.records.QueryRecord)
  summary.json                  {"<solver>-<modality>": summary, ...}, with --random-control also
                                "random-<solver>-<modality>" (frozen random-init mapper, first solver and
                                modality), with --imagenet-control "imagenet-<solver>-<modality>" (the frozen
                                mapper as pretraining started it: ImageNet backbone, the rest fresh from the
                                run's seed), and "chance" (poses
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
from pathlib import Path

from snapseg.infra import settings as settings_io
from snapseg.infra.errors import InputError
from snapseg.infra.settings import add_preset_argument, add_settings_arguments

from .config import PRESETS, LocalizeConfig

# LocalizeConfig field -> flag(s): the first name is the one every subcommand shares
FLAG_NAMES = {"solvers": ("solvers", "solver")}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", type=Path, required=True, help="dataset folder")
    p.add_argument("--mapper", type=Path, required=True, help="pretraining run folder (or its mapper.json)")
    p.add_argument("--out", type=Path, required=True, help="output folder (written whole)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    add_preset_argument(
        p, PRESETS, "settings every other source overrides: cpu (5k poses, coarse-to-fine), paper (the official 20k)"
    )
    add_settings_arguments(
        p,
        LocalizeConfig,
        LocalizeConfig.preset("cpu"),
        FLAG_NAMES,
        exclude=("preset_name",),
        base_name="the cpu preset",
    )


def settings(args: argparse.Namespace):
    return settings_io.resolve(LocalizeConfig, args, settings_io.preset_base(LocalizeConfig, args))


def run(args: argparse.Namespace) -> int:
    from .run import localize  # the evaluation (mapper, solvers, SfM baseline, report) only when it runs

    opts = settings(args)
    if args.out.exists() and not args.overwrite:
        raise InputError(args.out, "exists; pass --overwrite to replace it")
    result = localize(args.data, args.mapper, args.out, opts)
    for k, s in result.summaries.items():
        r, a = s["recall"], s["auc"]
        print(
            f"{k}: {s['queries']} queries, {s['seconds_per_query']:.2f} s/query, recall "
            + ", ".join(f"{t} {_fmt(v)}" for t, v in r.items())
            + "; AUC "
            + ", ".join(f"{t} {_fmt(v)}" for t, v in a.items())
        )
    print(f"results written to {args.out}")
    return 0


def _fmt(v: float | None) -> str:
    return "n/a" if v is None else f"{v:.1f}%"
