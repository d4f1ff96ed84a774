"""The demo's fine-tuning comparison over seeds: frozen controls over init seeds, pretrained against the
ImageNet-init control over labelled-subset seeds.

  python bench/bench_control_seeds.py --demo DEMO_OUT --out OUT [--seeds 0,1,2] [--steps N] [--train-fraction F]

On a finished `snapseg demo` folder (its data, pretraining run and, unless --steps and --train-fraction are
given, its pretrained head; a folder holding just ``data`` and ``pretrain`` links does too), `finetune` at the `cpu`
preset with the demo's train fraction and exactly its pretrained head's steps (or ``--steps``,
``--train-fraction``), for:

- ``pretrained``: the frozen pretrained mapper, labelled-subset seeds S;
- ``imagenet``: the frozen ImageNet-init control (init seed = the pretraining seed, the mapper exactly as
  pretraining started), subset seeds S; and init seeds pretraining seed + 1, + 2 at subset seed S[0];
- ``random``: the frozen random-init control, init seeds S at subset seed S[0].

Runs of one mapper share one feature cache, so a mapper's maps are built once. A finished run is skipped on
rerun. Writes OUT/seeds.json (every run's headline and per-class AP) and OUT/seeds.md, and prints the table:
each control's mean +- std over its seeds of mean AP, calibrated mean F1 and mean recall, and per subset seed
the gain of pretrained over the ImageNet-init control with the classes on which pretrained is not lower.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from dataclasses import dataclass
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from finetune.config import FinetuneConfig  # noqa: E402
from finetune.pipeline import finetune  # noqa: E402
from snapseg.data.classes import CLASSES  # noqa: E402
from snapseg.data.outputs import FinetuneRun  # noqa: E402

METRICS = (("mean_ap", "mean AP"), ("calibrated_mean_f1", "calibrated mean F1"), ("mean_recall", "mean recall"))


@dataclass(frozen=True)
class Run:
    mode: str
    subset_seed: int
    init_seed: int | None  # None: the mode's default (pretrained: none; imagenet: the pretraining seed)

    @property
    def name(self) -> str:
        init = "" if self.init_seed is None else f"-init{self.init_seed}"
        return f"{self.mode}-subset{self.subset_seed}{init}"

    @property
    def cache(self) -> str:  # one feature cache per mapper
        return f"features-{self.mode}" + ("" if self.init_seed is None else f"-init{self.init_seed}")


def plan(seeds: list[int], pretrain_seed: int) -> list[Run]:
    first = seeds[0]
    return (
        [Run("pretrained", s, None) for s in seeds]
        + [Run("imagenet", s, None) for s in seeds]
        + [Run("imagenet", first, pretrain_seed + k) for k in (1, 2)]
        + [Run("random", first, s) for s in seeds]
    )


def run_one(demo: Path, out: Path, r: Run, steps: int, fraction: float) -> dict:
    run = FinetuneRun(out / r.name)
    if not run.complete:
        opts = FinetuneConfig.preset(
            "cpu",
            mode=r.mode,
            seed=r.subset_seed,
            init_seed=r.init_seed,
            max_steps=steps,
            max_minutes=None,
            train_fraction=fraction,
            progress=False,
        )
        print(f"+ finetune {r.name} ({steps} steps)", flush=True)
        finetune(demo / "data", demo / "pretrain", run.root, opts, features_dir=out / r.cache)
    rep = run.report()
    return {
        "headline": rep["headline"],
        "ap": {c: rep["classes"][c]["ap"] for c in CLASSES},
        "trivial": rep["trivial"]["mean_ap"],
    }


def spread(values: list[float]) -> str:
    sd = statistics.stdev(values) if len(values) > 1 else 0.0
    return f"{statistics.mean(values):.3f} +- {sd:.3f}"


def table(results: dict[str, dict], runs: list[Run], seeds: list[int], pretrain_seed: int) -> str:
    groups = {
        f"pretrained (subset seeds {seeds})": [r for r in runs if r.mode == "pretrained"],
        f"imagenet (init seed {pretrain_seed}, subset seeds {seeds})": [
            r for r in runs if r.mode == "imagenet" and r.init_seed is None
        ],
        f"imagenet (subset seed {seeds[0]}, init seeds {pretrain_seed}..{pretrain_seed + 2})": [
            r for r in runs if r.mode == "imagenet" and (r.init_seed is not None or r.subset_seed == seeds[0])
        ],
        f"random (subset seed {seeds[0]}, init seeds {seeds})": [r for r in runs if r.mode == "random"],
    }
    lines = ["| runs | " + " | ".join(n for _, n in METRICS) + " |", "|---|" + "---:|" * len(METRICS)]
    for label, rs in groups.items():
        cells = [spread([results[r.name]["headline"][k] for r in rs]) for k, _ in METRICS]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    trivial = results[runs[0].name]["trivial"]
    lines += [
        "",
        f"Trivial mean AP {trivial:.3f}.",
        "",
        "| subset seed | pretrained - imagenet mean AP | "
        "calibrated mean F1 | mean recall | classes with pretrained AP >= imagenet |",
        "|---:|---:|---:|---:|---:|",
    ]
    for s in seeds:
        p, i = results[f"pretrained-subset{s}"], results[f"imagenet-subset{s}"]
        diffs = [p["headline"][k] - i["headline"][k] for k, _ in METRICS]
        wins = sum(p["ap"][c] >= i["ap"][c] for c in CLASSES)
        lines.append(f"| {s} | " + " | ".join(f"{d:+.3f}" for d in diffs) + f" | {wins} of {len(CLASSES)} |")
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--demo", type=Path, required=True, help="a finished `snapseg demo` folder")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--seeds", default="0,1,2", help="subset seeds, and the random-init control's init seeds")
    ap.add_argument("--steps", type=int, default=None, help="head steps (default: the demo's pretrained head's)")
    ap.add_argument("--train-fraction", type=float, default=None, help="default: the demo's")
    a = ap.parse_args()
    seeds = [int(s) for s in a.seeds.split(",")]
    pretrain_seed = int(json.loads((a.demo / "pretrain" / "pretrain.json").read_text()).get("seed", 0))
    runs = plan(seeds, pretrain_seed)
    a.out.mkdir(parents=True, exist_ok=True)
    if a.steps is None or a.train_fraction is None:  # the demo's pretrained head gives what is not set
        head = FinetuneRun(a.demo / "finetune-pretrained").report()
    steps = a.steps or int(head["steps"])
    fraction = a.train_fraction or float(head["train_fraction"])
    results = {r.name: run_one(a.demo, a.out, r, steps, fraction) for r in runs}
    md = f"{steps} head steps, train fraction {fraction:g}.\n\n" + table(results, runs, seeds, pretrain_seed)
    (a.out / "seeds.json").write_text(
        json.dumps({"steps": steps, "train_fraction": fraction, "runs": results}, indent=2) + "\n"
    )
    (a.out / "seeds.md").write_text(md)
    print(md)


if __name__ == "__main__":
    main()
