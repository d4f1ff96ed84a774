"""`snapseg demo`: the whole pipeline on the built-in synthetic city, resumable, with one report page.

Each stage runs in this process through its one typed entry point, with a settings object built on the stage's
preset (snapseg.app.demo_stages), and writes its documented outputs under DIR; a stage whose outputs are complete
is skipped on rerun. Before the first training stage the time plan prices the fixed work on this machine
(snapseg.app.demo_plan).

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
import time
from pathlib import Path
from typing import TYPE_CHECKING

from snapseg.data.outputs import FinetuneRun, LocalizeRun, PretrainRun
from snapseg.infra.atomic import remove_temporaries, write_json
from snapseg.infra.errors import SnapsegError
from snapseg.infra.runlock import locked

if TYPE_CHECKING:
    from .demo_stages import StageCall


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
    # the stages (torch, Lightning) load when the demo runs, not when `snapseg demo --help` reads its flags
    from . import demo_plan, demo_report, demo_stages

    out = Path(args.out)
    demo_stages.check_arguments(args, out)
    out.mkdir(parents=True, exist_ok=True)
    times_path, budgets_path = out / "stage_times.json", out / "stage_budgets.json"
    times: dict[str, float] = json.loads(times_path.read_text()) if times_path.is_file() else {}
    budgets: dict[str, float] = json.loads(budgets_path.read_text()) if budgets_path.is_file() else {}
    stages = demo_stages.stages()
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
            plan = demo_plan.price_fixed_work(args, out, planned, budget_s - (time.time() - t_start))
            write_json(out / "stage_plan.json", plan)
        minutes = demo_plan.stage_minutes(planned, planned.index(st), budget_s - (time.time() - t_start), times)
        if st.share:
            budgets[st.name] = round(minutes, 2)
            write_json(budgets_path, budgets)
        call = st.call(args, out, minutes)
        print(f"[{i}/{len(stages) + 1}] {st.name}: {call.describe()}", flush=True)
        t0 = time.time()
        _run_stage(st.name, call, out)
        times[st.name] = round(time.time() - t0, 1)
        write_json(times_path, times)
        print(f"    {st.name}: {times[st.name]:.0f} s", flush=True)
    t0 = time.time()
    summary = _summary(out, times)  # `times` is the same dict, so the report's own time lands in it
    plan_path = out / "stage_plan.json"
    summary["budget"] = {
        "minutes": args.budget_minutes,
        "stage_training_minutes": budgets,
        "plan": json.loads(plan_path.read_text()) if plan_path.is_file() else None,
    }
    page = demo_report.write_demo_report(out, summary)
    times["report"] = round(time.time() - t0, 1)
    write_json(times_path, times)
    write_json(out / "summary.json", summary)
    print(f"[{len(stages) + 1}/{len(stages) + 1}] report: {page}", flush=True)
    print(f"demo: {(time.time() - t_start) / 60:.1f} min of the {args.budget_minutes:g}-minute budget", flush=True)
    demo_report.print_summary(summary)
    return 0


def _run_stage(name: str, call: StageCall, out: Path) -> None:
    """One stage's entry point, run as `snapseg <stage>` runs it: under its output folder's lock, after removing
    the half-written files of a killed attempt; its error (one line and its exit status) names the stage."""
    try:
        with locked(call.folder, f"snapseg demo --out {out} ({name})"):
            remove_temporaries(call.folder)  # a killed run's temporaries: never taken as complete
            call.run()
    except SnapsegError as e:
        raise type(e)(e.path, f"{e.problem} (demo stage {name})") from None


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
