"""What a head needs to place objects: head steps to convergence, the loss weighting, and the frozen controls
over init seeds, all on one pretraining run's frozen maps (issue 35).

  python bench/bench_object_heads.py --data CITY --mapper PRETRAIN_RUN --out OUT
      [--steps 150,300,600,1200,2400] [--at 1200] [--weights sqrt,posweight,focal,paper,none] [--seeds 0,1,2]
      [--controls imagenet,random] [--train-fraction 0.5] [--results]

Every run is `finetune` at the `cpu` preset with exactly its head steps (no wall-time cap) on the same labelled
subset:

- ``steps``: the pretrained mapper's head at each step count, the default weighting (``sqrt``);
- ``weights``: the pretrained mapper's head at ``--at`` steps with each loss weighting;
- ``seeds``: at ``--at`` steps, the pretrained head over labelled-subset seeds, and the ``--controls`` over init
  seeds: the frozen ImageNet-init control (ImageNet backbone, the rest fresh) and the frozen random-init one.

Runs of one mapper share one feature cache, so its maps are built once; a head step's cost is the slope of wall
time over steps between the shortest and the longest run. A finished run is skipped on rerun. Writes
OUT/heads.json and OUT/heads.md and prints the table; with --results also bench/results/object_heads.json
(docs/benchmarks.md quotes it).

Columns: object F1 within 1 m (the reference instance matching: 8-connected components, centroids matched
greedily by score) averaged over the five object classes and per class, the cell-level object mean AP, the
overall mean AP, and how many object classes predict any cell at their calibrated threshold.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from dataclasses import dataclass
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench_frozen_cache import cpu_name  # noqa: E402  (bench/ is the script's folder)

from finetune.config import FinetuneConfig  # noqa: E402
from finetune.pipeline import finetune  # noqa: E402
from snapseg.data.classes import OBJECT_CLASSES  # noqa: E402
from snapseg.data.outputs import FinetuneRun  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results" / "object_heads.json"


@dataclass(frozen=True)
class Head:
    mode: str  # pretrained | imagenet | random
    steps: int
    weights: str = "sqrt"
    subset_seed: int = 0
    init_seed: int | None = None  # fresh mappers only

    @property
    def name(self) -> str:
        init = "" if self.init_seed is None else f"-init{self.init_seed}"
        return f"{self.mode}-{self.steps}steps-{self.weights}-subset{self.subset_seed}{init}"

    @property
    def features(self) -> str:  # one feature cache per mapper
        return f"features-{self.mode}" + ("" if self.init_seed is None else f"-init{self.init_seed}")


def plan(
    steps: list[int], at: int, weights: list[str], seeds: list[int], controls: tuple[str, ...] = ("imagenet", "random")
) -> list[Head]:
    heads = [Head("pretrained", s) for s in steps]
    heads += [Head("pretrained", at, w) for w in weights]
    heads += [Head("pretrained", at, subset_seed=s) for s in seeds]
    heads += [Head(m, at, init_seed=s) for m in controls for s in seeds]
    return list(dict.fromkeys(heads))  # the sqrt head at --at steps is in every sweep; train it once


def train_head(data: Path, mapper: Path, out: Path, h: Head, fraction: float) -> dict:
    """Train ``h`` (unless finished) and return its row: wall seconds (None when it was already there) and the
    object metrics of its report."""
    run = FinetuneRun(out / h.name)
    seconds = None
    if not run.complete:
        opts = FinetuneConfig.preset(
            "cpu",
            mode=h.mode,
            seed=h.subset_seed,
            init_seed=h.init_seed,
            class_weights=h.weights,
            max_steps=h.steps,
            max_minutes=None,
            train_fraction=fraction,
            progress=False,
        )
        print(f"+ finetune {h.name}", flush=True)
        t = time.perf_counter()
        finetune(data, mapper, run.root, opts, features_dir=out / h.features)
        seconds = round(time.perf_counter() - t, 1)
    rep = run.report()
    within, cal = rep["objects_within"]["1m"], rep["calibrated"]["classes"]
    return {
        **{k: getattr(h, k) for k in ("mode", "steps", "weights", "subset_seed", "init_seed")},
        "seconds": seconds,
        "object_f1_1m": within["mean_f1"],
        "object_f1_1m_classes": {c: within["classes"][c]["f1"] for c in OBJECT_CLASSES},
        "object_cell_map": rep["object"]["mean_ap"],
        "mean_ap": rep["mean_ap"],
        # a class predicts when some cell passes its calibrated threshold (true or false positives); the report's
        # top-level "classes" count at the paper's 0.5
        "predicting": sum(cal[c]["tp"] + cal[c]["fp"] > 0 for c in OBJECT_CLASSES),
        "trivial_object_f1_1m": rep["trivial"]["objects_within"]["1m"]["mean_f1"],
    }


def step_seconds(rows: list[dict]) -> float | None:
    """Seconds per head step: the slope of wall time between the shortest and longest timed step-sweep runs
    (feature caching and prediction cancel out; the first run also builds the maps, so it is left out)."""
    timed = sorted((r["steps"], r["seconds"]) for r in rows[1:] if _default_pretrained(r) and r["seconds"])
    if len(timed) < 2 or timed[-1][0] == timed[0][0]:
        return None
    return (timed[-1][1] - timed[0][1]) / (timed[-1][0] - timed[0][0])


def _default_pretrained(r: dict) -> bool:
    return r["mode"] == "pretrained" and r["weights"] == "sqrt" and r["subset_seed"] == 0


def _spread(values: list[float]) -> str:
    sd = statistics.stdev(values) if len(values) > 1 else 0.0
    return f"{statistics.mean(values):.3f} ± {sd:.3f}"


def table(results: dict) -> str:
    """The rows of a results file ({"cpu", "city", "mapper", "train_fraction", "at", "step_s", "rows"}) as docs
    quote them: the step sweep, the weighting sweep at ``at`` steps, then each mapper over its seeds there."""
    rows, at = results["rows"], results["at"]
    steps = sorted((r for r in rows if _default_pretrained(r)), key=lambda r: r["steps"])
    weights = [r for r in rows if r["mode"] == "pretrained" and r["steps"] == at and r["subset_seed"] == 0]
    f = lambda v: f"{v:.3f}"  # noqa: E731
    head = (
        "| head | steps | weighting | object F1 @ 1 m | "
        + " | ".join(OBJECT_CLASSES)
        + " | object cell mean AP | mean AP | object classes predicting |"
    )
    lines = [
        f"City {results['city']}, mapper {results['mapper']}, train fraction {results['train_fraction']:g}, "
        f"2-core {results['cpu']}; trivial object F1 @ 1 m {rows[0]['trivial_object_f1_1m']:.3f}; "
        + (f"{results['step_s'] * 1000:.0f} ms per head step." if results["step_s"] else "head step not timed."),
        "",
        head,
        "|---|---:|---|" + "---:|" * (len(OBJECT_CLASSES) + 4),
    ]
    for r in steps + [r for r in weights if r["weights"] != "sqrt"]:
        lines.append(
            f"| {r['mode']} | {r['steps']} | {r['weights']} | {f(r['object_f1_1m'])} | "
            + " | ".join(f(r["object_f1_1m_classes"][c]) for c in OBJECT_CLASSES)
            + f" | {f(r['object_cell_map'])} | {f(r['mean_ap'])} | {r['predicting']} of {len(OBJECT_CLASSES)} |"
        )
    lines += ["", "| mapper (seeds) | object F1 @ 1 m | object cell mean AP | mean AP |", "|---|---:|---:|---:|"]
    for mode in ("pretrained", "imagenet", "random"):
        rs = [r for r in rows if r["mode"] == mode and r["steps"] == at and r["weights"] == "sqrt"]
        if rs:
            seeds = ",".join(str(r["subset_seed"] if mode == "pretrained" else r["init_seed"]) for r in rs)
            kind = "subset" if mode == "pretrained" else "init"
            lines.append(
                f"| {mode} ({kind} seeds {seeds}; {rs[0]['steps']} steps) | "
                + " | ".join(_spread([r[k] for r in rs]) for k in ("object_f1_1m", "object_cell_map", "mean_ap"))
                + " |"
            )
    return "\n".join(lines) + "\n"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", type=Path, required=True, help="dataset folder with rasters")
    p.add_argument("--mapper", type=Path, required=True, help="a `snapseg pretrain` run folder")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--steps", default="150,300,600,1200,2400", help="head steps of the step sweep")
    p.add_argument("--at", type=int, default=1200, help="head steps of the weighting sweep and the seeds")
    p.add_argument("--weights", default="sqrt,posweight,focal,paper,none", help="loss weightings")
    p.add_argument("--seeds", default="0,1,2", help="subset seeds (pretrained) and init seeds (controls)")
    p.add_argument("--controls", default="imagenet,random", help="frozen controls trained at --at steps")
    p.add_argument("--train-fraction", type=float, default=0.5)
    p.add_argument("--results", action="store_true", help="also write bench/results/object_heads.json")
    a = p.parse_args()
    ints = lambda s: [int(v) for v in s.split(",") if v.strip()]  # noqa: E731
    controls = tuple(c for c in a.controls.split(",") if c)
    if set(controls) - {"imagenet", "random"}:
        p.error(f"--controls: imagenet and/or random, got {a.controls!r}")
    heads = plan(ints(a.steps), a.at, a.weights.split(","), ints(a.seeds), controls)
    a.out.mkdir(parents=True, exist_ok=True)
    rows = [train_head(a.data, a.mapper, a.out, h, a.train_fraction) for h in heads]
    results = {
        "cpu": cpu_name(),
        "city": a.data.name,
        "mapper": a.mapper.name,
        "train_fraction": a.train_fraction,
        "at": a.at,
        "step_s": step_seconds(rows),
        "rows": rows,
    }
    text = json.dumps(results, indent=2) + "\n"
    (a.out / "heads.json").write_text(text)
    if a.results:
        RESULTS.parent.mkdir(parents=True, exist_ok=True)
        RESULTS.with_suffix(".tmp").write_text(text)
        RESULTS.with_suffix(".tmp").replace(RESULTS)
    md = table(results)
    (a.out / "heads.md").write_text(md)
    print(md)


if __name__ == "__main__":
    main()
