"""What pretraining buys per CPU minute: localization recall and fine-tuning (mean AP, calibrated mean F1, mean
recall, beside the trivial constant row) vs pretraining time.

  python bench/bench_learning_curve.py --out OUT [--data CITY] [--minutes 2,5,10,20,40] [--seed 0]
                                      [--backbones bit_resnet,efficientnet_lite0]
                                      [--set mapper.backbone_frozen_stages=5 ... --name last-stage]
                                      [--pretrain-data MORE_SEGMENTS]

For every backbone B and budget M: `snapseg pretrain --preset cpu --max-minutes M` (ground-level backbone B as
`snapseg demo --backbone B` sets it: EfficientNet-Lite with its ImageNet weights, BiT from scratch; the aerial
encoder is the preset's) into OUT/pretrain-<B>-<M>min, then `snapseg localize` on the test split (RANSAC,
multi/streetview/aerial, with the random-init control, the ImageNet-init control when an encoder starts from
weights, and the chance row), then `snapseg finetune` on the frozen pretrained mapper and on the frozen
controls with the same number of head steps. The controls are the run's config with fresh weights at a fixed
seed, the same mappers at every budget, so they are localized and fine-tuned once per backbone. Each budget is
a separate run whose learning-rate schedule ends with it (the `cpu` preset's step budget is sized from the
measured step time). Without --data the demo city (`default` preset, --seed) is generated into OUT/data. A
finished budget is skipped on rerun.

Writes OUT/curve.json ({"budgets": [{minutes, steps, best_step, val, localization, finetune}]}), OUT/curve.md and
OUT/curve.png, and prints the table.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench_frozen_cache import cpu_name  # noqa: E402  (bench/ is the script's folder)

from snapseg.app.cli import main as snapseg  # noqa: E402
from snapseg.app.demo_stages import backbone_overrides, pretrain_config  # noqa: E402

VARIANTS = ("multi", "streetview", "aerial")
FT_METRICS = (
    ("mean_ap", "mean AP"),
    ("calibrated_mean_f1", "calibrated mean F1"),
    ("mean_recall", "mean recall"),
    ("object_f1_1m", "object F1 @ 1 m"),
)


def backbone_settings(backbone: str | None) -> list[str]:
    """pretrain flags for ``--backbone``, as `snapseg demo --backbone` sets the mapper (demo_stages.backbone_overrides)."""
    return [a for k, v in backbone_overrides(backbone).items() for a in ("--set", f"mapper.{k}={v}")]


def _run(argv: list[str]) -> None:
    print("+ snapseg " + " ".join(argv), flush=True)
    if snapseg(argv) != 0:
        raise SystemExit(f"failed: snapseg {' '.join(argv)}")


def _json(path: Path) -> dict:
    return json.loads(path.read_text())


def budget(out: Path, data: Path, backbone: str, minutes: float, args) -> dict:
    tag = f"{args.name or backbone}-{minutes:g}min"
    seed = args.run_seed
    control = backbone + (f"-seed{seed}" if seed else "")  # the controls' fine-tuning folders of this run seed
    # the ImageNet-init control applies when an encoder starts from weights (the cpu preset's aerial one does)
    imagenet = pretrain_config("cpu", backbone).mapper.has_backbone_weights
    run, loc = out / f"pretrain-{tag}", out / f"localize-{tag}"
    if not (run / "last" / "mapper.json").is_file():
        _run(
            [
                "pretrain",
                "--data",
                str(args.pretrain_data or data),
                "--out",
                str(run),
                "--preset",
                "cpu",
                "--max-minutes",
                f"{minutes:g}",
                "--max-steps",
                str(args.max_steps),
                *backbone_settings(backbone),
                *(a for kv in args.set for a in ("--set", kv)),
                *(["--set", f"seed={seed}"] if seed else []),
            ]
        )
    cache = ["--frozen-cache", str(run / "frozen-cache")]  # the frozen units' outputs pretraining computed
    controls = _control_rows(out, args.name or backbone)
    if not (loc / "summary.json").is_file():
        _run(
            [
                "localize",
                "--data",
                str(data),
                "--mapper",
                str(run),
                "--out",
                str(loc),
                "--solver",
                "ransac",
                "--modalities",
                ",".join(VARIANTS),
                *([] if controls else ["--random-control", *(["--imagenet-control"] if imagenet else [])]),
                "--num-poses",
                "5000",
                "--coarse-to-fine",
                "--max-queries",
                str(args.queries),
                "--figures",
                "0",
                "--seed",  # RANSAC sampling and the random-init control's weights
                str(seed),
                *cache,
            ]
        )
    ft = {}
    # the ImageNet-init control starts as pretraining did (its seed); the random-init one is drawn from the run seed
    modes = [("pretrained", []), ("random", ["--random-init", "--init-seed", str(seed)])] + (
        [("imagenet", ["--imagenet-init"])] if imagenet else []
    )
    for mode, flag in modes:
        folder = out / f"finetune-{mode}-{tag if mode == 'pretrained' else control}"
        if not (folder / "report.json").is_file():
            _run(
                [
                    "finetune",
                    "--data",
                    str(data),
                    "--mapper",
                    str(run),
                    "--out",
                    str(folder),
                    *flag,
                    "--max-steps",
                    str(args.head_steps),
                    "--set",
                    "max_minutes=null",  # exactly head_steps for every mapper: no wall-time cap on a loaded machine
                    "--train-fraction",
                    "0.5",
                    "--quiet",
                    *cache,
                ]
            )
        ft[mode] = _json(folder / "report.json")
    summary = {**controls, **_json(loc / "summary.json")}  # the first budget's own summary holds the controls
    best = max((int(p.stem.split("=")[1]) for p in (run / "checkpoints").glob("best-step=*.ckpt")), default=None)
    steps, val = _training_log(run)
    return {
        "backbone": backbone,
        "name": args.name or backbone,
        "city": data.name,
        "run_seed": seed,
        "settings": args.set,
        "minutes": minutes,
        "steps": steps,
        "best_step": best,
        "val": val,
        "localization": {
            k: {"recall": v["recall"], "auc": v["auc"], "queries": v["queries"]} for k, v in summary.items()
        },
        "finetune": {
            **{
                m: {
                    **r["headline"],
                    "steps": r["steps"],
                    "recall": {c: v["recall"] for c, v in r["classes"].items()},
                    "ap": {c: v["ap"] for c, v in r["classes"].items()},
                }
                for m, r in ft.items()
            },
            "trivial": ft["pretrained"]["trivial"]["headline"],
        },
    }


RESULTS = Path(__file__).resolve().parent / "results" / "learning_curve.json"


def add_results(rows: list[dict]) -> None:
    """Merge ``rows`` into bench/results/learning_curve.json (a row of the same settings and budget is replaced)."""
    old = json.loads(RESULTS.read_text()) if RESULTS.is_file() else {"budgets": []}
    key = lambda r: (r["city"], r["name"], r["minutes"], r["run_seed"])  # noqa: E731
    new = {key(r) for r in rows}
    merged = [r for r in old["budgets"] if key(r) not in new] + rows
    merged.sort(key=key)
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    tmp = RESULTS.with_suffix(".tmp")
    tmp.write_text(json.dumps({"cpu": cpu_name(), "budgets": merged}, indent=2) + "\n")
    tmp.replace(RESULTS)


def _control_rows(out: Path, name: str) -> dict:
    """The frozen controls' localization rows of an earlier budget of the settings ``name`` ({} before the first):
    a control is the run's config with fresh weights at a fixed seed, the same mapper at every budget."""
    for path in sorted(out.glob(f"localize-{name}-*min/summary.json")):
        rows = {k: v for k, v in _json(path).items() if k.startswith(("random-", "imagenet-"))}
        if rows:
            return rows
    return {}


def _training_log(run: Path) -> tuple[int | None, dict]:
    """(last logged optimizer step, the validation row with the lowest val/loss) of a pretraining run."""
    rows = [r for path in sorted((run / "logs").glob("version_*/metrics.csv")) for r in csv.DictReader(path.open())]
    steps = [int(r["step"]) for r in rows if r.get("step")]
    vals = [r for r in rows if r.get("val/loss")]
    best = min(vals, key=lambda r: float(r["val/loss"]), default={})
    return max(steps, default=None), {
        k.split("/", 1)[1]: round(float(best[k]), 4)
        for k in ("val/loss", "val/loss_chance", "val/point_rank")
        if best.get(k)
    }


FT_MODES = ("pretrained", "random", "imagenet", "trivial")
LOC_ROWS = (
    ("ransac-multi", "multi"),
    ("ransac-streetview", "streetview"),
    ("ransac-aerial", "aerial"),
    ("random-ransac-multi", "random-init multi"),
    ("imagenet-ransac-multi", "ImageNet-init multi"),
    ("chance", "chance"),
)


def table(rows: list[dict]) -> str:
    """One line per (backbone, budget): validation, R@2.5m/5deg of every localization row, and each fine-tuning
    metric for the pretrained mapper, its frozen controls and the trivial constant."""
    head = (
        "| settings | city | seed | minutes | steps (best) | best val loss (chance) | val point rank | "
        + " | ".join(f"R@2.5m/5° {label}" for _, label in LOC_ROWS)
        + " | "
        + " | ".join(f"fine-tune {name}: " + " / ".join(FT_MODES) for _, name in FT_METRICS)
        + " |"
    )
    lines = [head, "|---|---|" + "---:|" * (5 + len(LOC_ROWS) + len(FT_METRICS))]
    f = lambda v: "n/a" if v is None else f"{v:.3f}"  # noqa: E731
    for r in rows:
        loc, ft, v = r["localization"], r["finetune"], r["val"]
        rec = [loc.get(k, {}).get("recall", {}).get("2.5m_5deg") for k, _ in LOC_ROWS]
        ft_cells = [" / ".join(f(ft.get(m, {}).get(k)) for m in FT_MODES) for k, _ in FT_METRICS]
        lines.append(
            f"| {r['name']} | {r['city']} | {r['run_seed']} | {r['minutes']:g} | {r['steps']} ({r['best_step']}) | "
            f"{v.get('loss')} ({v.get('loss_chance')}) | {v.get('point_rank')} | "
            + " | ".join("n/a" if c is None else f"{c:.2f}%" for c in rec)
            + " | "
            + " | ".join(ft_cells)
            + " |"
        )
    return "\n".join(lines) + "\n"


def results_table(results: dict) -> str:
    """The table of a results file ({"cpu", "budgets": rows}, bench/results/learning_curve.json) as docs quote
    it."""
    return f"One torch thread per run, two runs at a time, 2-core {results['cpu']}.\n\n" + table(results["budgets"])


def figure(rows: list[dict], path: Path) -> None:
    """Localization recall (multi) and each fine-tuning metric against pretraining minutes: one colour per
    backbone, solid = pretrained, dashed = its frozen ImageNet-init control, dotted = random-init."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(16, 4), layout="constrained")
    ax1, *axes = fig.subplots(1, 1 + len(FT_METRICS))
    backbones = list(dict.fromkeys(r.get("backbone", "bit_resnet") for r in rows))
    styles = (
        ("pretrained", "o-", "ransac-multi"),
        ("imagenet", "s--", "imagenet-ransac-multi"),
        ("random", "x:", "random-ransac-multi"),
    )
    for color, b in zip(("C0", "C1", "C2", "C3"), backbones):
        rs = [r for r in rows if r.get("backbone", "bit_resnet") == b]
        t = [r["minutes"] for r in rs]
        for mode, style, key in styles:
            y = [r["localization"].get(key, {}).get("recall", {}).get("2.5m_5deg") for r in rs]
            if any(v is not None for v in y):
                ax1.plot(t, y, style, color=color, label=f"{b} {mode}")
            for ax, (k, _) in zip(axes, FT_METRICS):
                y = [r["finetune"].get(mode, {}).get(k) for r in rs]
                if any(v is not None for v in y):
                    ax.plot(t, y, style, color=color, label=f"{b} {mode}")
    t_all = sorted({r["minutes"] for r in rows})
    for ax, (k, name) in zip(axes, FT_METRICS):
        ax.plot(
            t_all,
            [next(r["finetune"]["trivial"].get(k) for r in rows if r["minutes"] == m) for m in t_all],
            "--",
            color="0.5",
            label="trivial constant",
        )
        ax.set(xscale="log", xlabel="pretraining minutes (2 CPU cores)", ylabel=name, title=f"fine-tuning: {name}")
    ax1.set(
        xscale="log",
        xlabel="pretraining minutes (2 CPU cores)",
        ylabel="recall at 2.5 m / 5° (%)",
        title="held-out localization (multi)",
    )
    for ax in (ax1, *axes):
        ax.set_xticks(t_all, [f"{m:g}" for m in t_all])
        ax.minorticks_off()
        ax.legend(fontsize=7)
    fig.savefig(path, dpi=110)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument(
        "--data", type=Path, default=None, help="dataset folder with rasters (default: generate the demo city)"
    )
    p.add_argument("--minutes", default="2,5,10,20,40", help="pretraining budgets, comma-separated")
    p.add_argument("--seed", type=int, default=0, help="city seed when --data is not given")
    p.add_argument("--max-steps", type=int, default=100_000, help="step cap (the time budget normally ends a run)")
    p.add_argument("--queries", type=int, default=64, help="test queries localized per budget")
    p.add_argument("--head-steps", type=int, default=600, help="fine-tuning head steps (every mapper)")
    p.add_argument(
        "--backbones",
        default="bit_resnet,efficientnet_lite0",
        help="ground-level backbones run side by side (EfficientNet-Lite with its ImageNet weights)",
    )
    p.add_argument(
        "--pretrain-data", type=Path, default=None, help="dataset to pretrain on (default: --data, which evaluates)"
    )
    p.add_argument(
        "--run-seed",
        type=int,
        default=0,
        help="pretraining seed, RANSAC seed and the frozen controls' init seeds (use a --name per seed)",
    )
    p.add_argument("--set", action="append", default=[], help="pretraining setting KEY=VALUE (repeatable)")
    p.add_argument("--name", default=None, help="label of these settings in folder names and tables (the backbone)")
    p.add_argument(
        "--results", action="store_true", help="also add the rows to bench/results/learning_curve.json (docs quote it)"
    )
    args = p.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    data = args.data
    if data is None:
        data = args.out / "data"
        if not (data / "dataset.json").is_file():
            _run(["synth", "--out", str(data), "--preset", "default", "--seed", str(args.seed)])
        _run(["rasterize", "--data", str(data)])
    minutes = [float(m) for m in args.minutes.split(",") if m.strip()]
    rows = [budget(args.out, data, b, m, args) for b in args.backbones.split(",") for m in minutes]
    (args.out / "curve.json").write_text(json.dumps({"data": str(data), "budgets": rows}, indent=2) + "\n")
    if args.results:
        add_results(rows)
    md = table(rows)
    (args.out / "curve.md").write_text(md)
    figure(rows, args.out / "curve.png")
    print(md)


if __name__ == "__main__":
    main()
