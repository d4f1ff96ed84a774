"""`snapseg demo`: the whole pipeline on the built-in synthetic city, resumable, with one report page.

Stages run through the same subcommands a user would call (dispatched lazily via snapseg.cli), each
writing its documented outputs under DIR; a stage whose outputs are complete is skipped on rerun.

    DIR/data                  dataset (synth) + rasters/ (rasterize)
    DIR/pretrain              mapper run (mapper.safetensors + mapper.json, checkpoints, metrics)
    DIR/localize              localization evaluation (summary.json per solver/modality)
    DIR/finetune-pretrained   semantic head on the frozen pretrained mapper
    DIR/finetune-random       the control: the same head on a frozen, freshly initialised mapper, same steps
    DIR/finetune-imagenet     the control: the same head on the frozen mapper as pretraining started it (ImageNet
                              backbone, the rest fresh from the pretraining seed), same steps
    DIR/finetune-scratch      the baseline: the same head + a fresh mapper trained end to end, at least as long
    DIR/report/index.html     one static page with tables and figures
    DIR/summary.json          stage wall times, pretraining curve, localization summary, fine-tuning reports
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING

from snapseg.data.outputs import DatasetFolder, FinetuneRun, LocalizeRun, PretrainRun
from snapseg.infra.atomic import write_json

if TYPE_CHECKING:
    from pretrain.config import PretrainConfig


@dataclass
class Stage:
    name: str
    done: Callable[[Path], bool]  # are the stage's outputs complete?
    argv: Callable[[argparse.Namespace, Path, float], list[str]]  # (args, out, minutes) -> snapseg argv
    share: float  # share of the budget left for training, once the fixed costs are set aside
    at_least_as_long_as: str | None = None  # a stage whose wall time is this stage's minimum budget
    skip: Callable[[Path], str | None] = lambda o: None  # why the stage does not apply to this run (None: it does)
    # expected wall time outside the training budget (start-up, maps, solves, predictions): priced on this machine
    # before the first training stage (price_fixed_work); the stages before it train nothing
    fixed_s: float = 0.0


def _steps_of(run: Path) -> str:
    """The optimizer steps a finished fine-tuning run trained for (its report.json)."""
    return str(FinetuneRun(run).steps)


def _finetune(
    name: str, *extra: str, same_steps_as: str | None = None
) -> Callable[[argparse.Namespace, Path, float], list[str]]:
    """argv of a fine-tuning stage: time-budgeted, or exactly as many head steps as ``same_steps_as``."""

    def argv(a: argparse.Namespace, o: Path, m: float) -> list[str]:
        if same_steps_as:
            budget = ["--max-steps", _steps_of(o / same_steps_as)]
        else:
            budget = [
                "--max-minutes",
                f"{m:.2f}",
                *(["--max-steps", str(a.finetune_steps)] if a.finetune_steps else []),
            ]
        return [
            "finetune",
            "--data",
            str(o / "data"),
            "--mapper",
            str(o / "pretrain"),
            "--out",
            str(o / name),
            "--train-fraction",
            str(a.train_fraction),
            "--preset",
            "cpu",  # validation every 100 steps; the budget below replaces its 3 minutes
            "--frozen-cache",  # the frozen ImageNet units' outputs of pretraining, localization and other heads
            str(PretrainRun(o / "pretrain").frozen_cache),
            *extra,
            *budget,
        ]

    return argv


def _backbone_overrides(backbone: str | None) -> dict[str, str | int]:
    """Mapper settings for ``--backbone``: EfficientNet-Lite with its ImageNet weights (frozen as the preset
    says), BiT without weights and trained whole."""
    if backbone is None:
        return {}
    if backbone == "bit_resnet":
        return {"backbone": backbone, "backbone_weights": "none", "backbone_frozen_stages": 0}
    return {"backbone": backbone, "backbone_weights": "imagenet"}


def pretrain_config(preset: str, backbone: str | None) -> PretrainConfig:
    """The pretraining config the demo trains with: ``preset`` with the mapper settings of ``--backbone``."""
    from pretrain.config import PretrainConfig  # lazy: the stage loads when a plan is made, not at CLI start

    cfg = PretrainConfig.preset(preset)
    return replace(cfg, mapper=replace(cfg.mapper, **_backbone_overrides(backbone)))


def backbone_settings(backbone: str | None) -> list[str]:
    """pretrain flags for ``--backbone`` (:func:`_backbone_overrides`)."""
    return [a for k, v in _backbone_overrides(backbone).items() for a in ("--set", f"mapper.{k}={v}")]


def _no_backbone_weights(o: Path) -> str | None:
    """Why the ImageNet-init control does not apply: the pretrained mapper's backbones started from no weights."""
    from snapseg.model import NeuralMapper  # torch: already imported by the pretraining stage before this is asked

    if not NeuralMapper.read_config(PretrainRun(o / "pretrain").mapper).has_backbone_weights:
        return "the mapper's backbones started from no weights: it would equal finetune-random"
    return None


def _synth_args(a: argparse.Namespace, o: Path, m: float) -> list[str]:
    """`snapseg synth`: the demo's city."""
    return [
        "synth",
        "--out",
        str(o / "data"),
        "--preset",
        a.preset,
        "--seed",
        str(a.seed),
        *(["--segments", str(a.segments)] if a.segments else []),
        "--workers",
        str(a.workers),
    ]


def _pretrain_args(a: argparse.Namespace, o: Path, m: float) -> list[str]:
    """`snapseg pretrain` for ``m`` minutes."""
    return [
        "pretrain",
        "--data",
        str(o / "data"),
        "--out",
        str(o / "pretrain"),
        "--preset",
        a.pretrain_preset,
        "--max-minutes",
        f"{m:.2f}",
        *(["--max-steps", str(a.pretrain_steps)] if a.pretrain_steps else []),
        *backbone_settings(a.backbone),
    ]


def _localize_args(a: argparse.Namespace, o: Path, m: float) -> list[str]:
    """`snapseg localize` with the pretrained mapper and its controls, at the cpu preset."""
    return [
        "localize",
        "--data",
        str(o / "data"),
        "--mapper",
        str(o / "pretrain"),
        "--out",
        str(o / "localize"),
        "--overwrite",
        "--solvers",
        a.solvers,
        "--modalities",
        "multi,streetview,aerial",
        "--random-control",
        "--imagenet-control",
        "--frozen-cache",
        str(PretrainRun(o / "pretrain").frozen_cache),
        # 5k hypotheses + coarse-to-fine refinement, voting at 10 deg bins (localize.run.PRESETS)
        "--preset",
        "cpu",
        *(["--max-queries", str(a.max_queries)] if a.max_queries else []),
    ]


def _stages() -> list[Stage]:
    """The demo's stages in order: (name, done?, arguments, share of the time left, ...)."""
    return [
        Stage(
            "synth",
            lambda o: DatasetFolder(o / "data").complete,
            _synth_args,
            0.0,
        ),
        Stage(
            "rasterize",
            lambda o: False,  # cheap, and skips the tiles already done
            lambda a, o, m: ["rasterize", "--data", str(o / "data"), "--workers", str(a.workers)],
            0.0,
        ),
        Stage(
            "pretrain",
            lambda o: PretrainRun(o / "pretrain").complete,
            _pretrain_args,
            0.64,
        ),
        Stage(
            "localize",
            lambda o: LocalizeRun(o / "localize").complete,
            _localize_args,
            0.0,
        ),
        Stage(
            "finetune-pretrained",
            lambda o: FinetuneRun(o / "finetune-pretrained").complete,
            _finetune("finetune-pretrained"),
            0.09,
        ),
        Stage(
            "finetune-random",
            lambda o: FinetuneRun(o / "finetune-random").complete,
            _finetune("finetune-random", "--random-init", same_steps_as="finetune-pretrained"),
            0.09,
        ),
        Stage(
            "finetune-imagenet",
            lambda o: FinetuneRun(o / "finetune-imagenet").complete,
            _finetune("finetune-imagenet", "--imagenet-init", same_steps_as="finetune-pretrained"),
            0.09,
            skip=_no_backbone_weights,
        ),
        Stage(
            "finetune-scratch",
            lambda o: FinetuneRun(o / "finetune-scratch").complete,
            _finetune("finetune-scratch", "--from-scratch"),
            0.09,
            at_least_as_long_as="finetune-pretrained",
        ),
    ]


def fixed_total(stages: list[Stage], i: int = 0) -> float:
    """Seconds ``stages[i:]`` spend outside their training budgets; a stage held to another's wall time
    (``at_least_as_long_as``) also trains that stage's fixed cost."""
    fixed = {s.name: s.fixed_s for s in stages}
    return sum(s.fixed_s + fixed.get(s.at_least_as_long_as or "", 0.0) for s in stages[i:])


def stage_minutes(stages: list[Stage], i: int, left_s: float, times: dict[str, float]) -> float:
    """Training minutes of ``stages[i]``: its share of the ``left_s`` seconds left once the fixed costs of
    ``stages[i:]`` are set aside (so a stage that ran over its plan shrinks the later ones), at least 0.5,
    and at least the wall time of the stage it is compared with (``at_least_as_long_as``, from ``times``).
    A stage held to another's wall time trains that stage's fixed cost longer, so it counts as fixed too."""
    rest = stages[i:]
    trainable = left_s - fixed_total(stages, i)
    st = rest[0]
    minutes = max(0.5, trainable * st.share / max(sum(s.share for s in rest), 1e-9) / 60)
    if st.at_least_as_long_as:
        minutes = max(minutes, times.get(st.at_least_as_long_as, 0.0) / 60)
    return minutes


def price_fixed_work(args: argparse.Namespace, out: Path, planned: list[Stage], left_s: float) -> dict:
    """Set the ``fixed_s`` of the ``planned`` stages from the city's counts and maps timed on this machine
    (:mod:`snapseg.app.demo_plan`), drop the ImageNet-init stage when the backbones start from no weights, print
    the plan in one line (and one more when the budget cannot hold it) and return it for summary.json."""
    # lazy: the stages and torch load when the plan is made, not when the CLI starts
    from .demo_plan import city_work, fixed_seconds, time_maps

    cfg = pretrain_config(args.pretrain_preset, args.backbone)
    weights = cfg.mapper.has_backbone_weights
    if not weights:
        planned[:] = [s for s in planned if s.name != "finetune-imagenet"]
    work = city_work(out / "data", args.train_fraction, args.max_queries, controls=1 + weights)
    maps = time_maps(out / "data", cfg)
    fixed = fixed_seconds(work, maps)
    for st in planned:
        st.fixed_s = fixed.get(st.name, st.fixed_s)
    total = fixed_total(planned)
    train_s = left_s - total
    print(
        f"plan: {total / 60:.1f} min of fixed work on this machine (a neural map {maps.cold:.2f} s, "
        f"{maps.warm:.2f} s from the frozen-prefix cache; "
        f"{work.queries} localization queries), {max(train_s, 0) / 60:.1f} min left for training",
        flush=True,
    )
    floors = 60 * sum(0.5 for s in planned if s.share)  # every training stage at its 0.5-minute floor
    if train_s < floors:
        need = (args.budget_minutes * 60 - left_s + total + floors) / 60
        print(
            f"plan: the {args.budget_minutes:g}-minute budget is too small for this city here: "
            f"expect about {need:.0f} min (`--minutes {need:.0f}` plans for it; --max-queries fewer queries)",
            flush=True,
        )
    return {
        "map_seconds": round(maps.cold, 3),
        "cached_map_seconds": round(maps.warm, 3),
        "work": asdict(work),
        "fixed_seconds": {k: round(v, 1) for k, v in fixed.items()},
    }


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="demo-out", help="output folder (rerunning resumes where it stopped)")
    p.add_argument(
        "--minutes",
        "--budget-minutes",
        dest="budget_minutes",
        type=float,
        default=14.0,
        help="wall-time budget from the demo's start: each training stage gets its share of the time left when it "
        "starts (a fresh `make demo` adds ~1.5 min of set-up)",
    )
    p.add_argument("--preset", default="default", choices=["tiny", "default", "paper"], help="synthetic city preset")
    p.add_argument("--segments", type=int, default=None, help="number of city segments (default: the preset's)")
    p.add_argument("--seed", type=int, default=0, help="random seed of the city")
    p.add_argument("--workers", type=int, default=2, help="parallel workers for synth and rasterize")
    p.add_argument("--pretrain-preset", default="cpu", choices=["tiny", "cpu", "paper"], help="mapper/training preset")
    p.add_argument(
        "--backbone",
        default=None,
        help="ground-level image backbone: bit_resnet, or efficientnet_lite0/1/2 with its ImageNet weights "
        "(default: the pretraining preset's)",
    )
    p.add_argument("--pretrain-steps", type=int, default=None, help="cap on pretraining steps")
    p.add_argument(
        "--finetune-steps", type=int, default=None, help="cap on fine-tuning steps (default: the cpu preset's, 1000)"
    )
    p.add_argument("--train-fraction", type=float, default=0.5, help="share of labelled train tiles for fine-tuning")
    p.add_argument("--max-queries", type=int, default=48, help="cap on localization queries (evenly spread)")
    p.add_argument(
        "--solvers",
        default="ransac",
        help="localization solvers (comma-separated; 'ransac,voting' adds the FFT voting baseline, ~1.3 s/query)",
    )


def run(args: argparse.Namespace) -> int:
    from snapseg.cli import main as snapseg_main
    from snapseg.infra.errors import InputError

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    times_path, budgets_path = out / "stage_times.json", out / "stage_budgets.json"
    times: dict[str, float] = json.loads(times_path.read_text()) if times_path.is_file() else {}
    budgets: dict[str, float] = json.loads(budgets_path.read_text()) if budgets_path.is_file() else {}
    stages = _stages()
    planned = list(stages)  # the stages still counted in the time plan (a skipped one gives its time back)
    budget_s = args.budget_minutes * 60
    t_start = time.time()
    plan: dict | None = None
    for i, st in enumerate(stages, 1):
        if st.done(out):
            print(f"[{i}/{len(stages) + 1}] {st.name}: done already, skipped", flush=True)
            continue
        if why := st.skip(out):
            print(f"[{i}/{len(stages) + 1}] {st.name}: skipped ({why})", flush=True)
            if st in planned:  # the plan may have left it out already
                planned.remove(st)
            continue
        if st.share and plan is None:
            plan = price_fixed_work(args, out, planned, budget_s - (time.time() - t_start))
            write_json(out / "stage_plan.json", plan)
        minutes = stage_minutes(planned, planned.index(st), budget_s - (time.time() - t_start), times)
        if st.share:
            budgets[st.name] = round(minutes, 2)
            write_json(budgets_path, budgets)
        argv = st.argv(args, out, minutes)
        print(f"[{i}/{len(stages) + 1}] {st.name}: snapseg {' '.join(argv)}", flush=True)
        t0 = time.time()
        rc = snapseg_main(argv)
        if rc != 0:
            raise InputError(out, f"stage {st.name} failed with exit status {rc}")
        times[st.name] = round(time.time() - t0, 1)
        write_json(times_path, times)
        print(f"    {st.name}: {times[st.name]:.0f} s", flush=True)
    from .demo_report import write_demo_report

    t0 = time.time()
    summary = _summary(out, times)  # `times` is the same dict, so the report's own time lands in it
    plan_path = out / "stage_plan.json"
    summary["budget"] = {
        "minutes": args.budget_minutes,
        "stage_training_minutes": budgets,
        "plan": json.loads(plan_path.read_text()) if plan_path.is_file() else None,
    }
    page = write_demo_report(out, summary)
    times["report"] = round(time.time() - t0, 1)
    write_json(times_path, times)
    write_json(out / "summary.json", summary)
    print(f"[{len(stages) + 1}/{len(stages) + 1}] report: {page}", flush=True)
    print(f"demo: {(time.time() - t_start) / 60:.1f} min of the {args.budget_minutes:g}-minute budget", flush=True)
    _print_summary(summary)
    return 0


FINETUNE_RUNS = {
    "pretrained": "finetune-pretrained",
    "random": "finetune-random",
    "imagenet": "finetune-imagenet",
    "scratch": "finetune-scratch",
}


def _pretrain_curve(run: Path) -> list[dict]:
    """The validation rows of a pretraining run's metrics.csv files (one per attempt): step, loss, chance
    level, recall, rank. A step logged by several attempts (a killed one trained past its last checkpoint)
    keeps the later attempt's row; a row cut short by a kill is skipped."""
    rows: dict[int, dict] = {}
    for r in PretrainRun(run).metrics():
        if r.get("val/loss") and None not in r.values():
            rows[int(r["step"])] = {
                k.split("/", 1)[1]: round(float(r[k]), 4) for k in r if k.startswith("val/") and r[k]
            } | {"step": int(r["step"])}
    return [rows[k] for k in sorted(rows)]


HEADLINE = (("mean_ap", "mean AP"), ("calibrated_mean_f1", "calibrated mean F1"), ("mean_recall", "mean recall"))


def _summary(out: Path, times: dict[str, float]) -> dict:
    """summary.json: stage times, the pretraining curve, localization, and ``finetune``: the report.json of
    every fine-tuning mode (None if not run) plus ``trivial``, the pretrained run's trivial row (the best
    constant prediction, from the train labels; the runs share the test split and the train fraction)."""
    finetune = {
        mode: FinetuneRun(out / run).report() if FinetuneRun(out / run).complete else None
        for mode, run in FINETUNE_RUNS.items()
    }
    first = next((r for r in finetune.values() if r and "trivial" in r), None)
    finetune["trivial"] = {"mode": "trivial", **first["trivial"]} if first else None
    return {
        "stage_seconds": times,
        "pretrain": {"validation": _pretrain_curve(out / "pretrain")},
        "localization": LocalizeRun(out / "localize").summary() if LocalizeRun(out / "localize").complete else None,
        "finetune": finetune,
    }


def _print_summary(summary: dict) -> None:
    from finetune.instances import lead_numbers
    from snapseg.data.classes import CLASSES

    runs = summary["finetune"]
    fmt = lambda v: "   -  " if v is None else f"{v:6.3f}"  # noqa: E731
    print("\nsemantic maps        " + "".join(f"{m:>12}" for m in runs))
    for key, name in HEADLINE:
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
