"""Do the inputs carry the thin objects? The semantic head on the orthophoto's own pixels against the head on
the frozen neural maps, same pipeline, same steps.

  python bench/bench_object_oracle.py --demo DEMO_OUT --out OUT [--steps 300]

On a finished `snapseg demo` folder, two `finetune` runs (the `cpu` preset, the demo's train fraction, exactly
``--steps`` head steps, the unchanged training, calibration and scoring of `finetune.pipeline`):

- ``neural-map``: the frozen pretrained mapper (its cached maps, copied from DEMO_OUT/finetune-pretrained);
- ``orthophoto``: the same cache entries with the features replaced by the orthophoto itself: at each cell
  (0.2 m) the RGB of four points 5 cm around its centre (12 channels, standardised on the train tiles, then
  zeros up to the mapper's channel count), valid where the orthophoto covers the cell. The digests stay the pretrained mapper's, so the
  pipeline trains and scores on these entries as if the mapper had produced them.

A pole is 0.1-0.3 m wide: 1-3 orthophoto pixels. If the head finds poles in the pixels but not in the maps,
the mapper loses them; if in neither, the orthophoto does not show them at this resolution. Prints per-class
test AP and the objects' precision and F1 at their calibrated thresholds for both runs, beside the trivial row.
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from finetune.config import FinetuneConfig  # noqa: E402
from finetune.features import content_digest  # noqa: E402
from finetune.pipeline import finetune  # noqa: E402
from snapseg.data.classes import CLASSES  # noqa: E402
from snapseg.data.dataset import DatasetReader  # noqa: E402
from snapseg.data.outputs import FinetuneRun  # noqa: E402
from snapseg.data.tensors import load_aerial  # noqa: E402
from snapseg.geo.tiles import Tile  # noqa: E402
from snapseg.infra.atomic import save_npz  # noqa: E402
from snapseg.model.aerial import sample_north_up  # noqa: E402

OFFSETS = ((-0.05, -0.05), (-0.05, 0.05), (0.05, -0.05), (0.05, 0.05))  # metres around a cell centre


def orthophoto_features(reader: DatasetReader, segment: str, tile: Tile) -> tuple[np.ndarray, np.ndarray]:
    """(12, rows, cols) orthophoto RGB at four points around each cell centre, 0 where the orthophoto does not
    cover all four; (rows, cols) validity."""
    aerial = load_aerial(reader, reader.segment(segment).aerial[0])
    centers = torch.as_tensor(tile.cell_centers("world"))
    parts, valid = [], None
    for dx, dy in OFFSETS:
        rgb, ok = sample_north_up(aerial.image.double(), aerial.origin, aerial.gsd, centers + torch.tensor([dx, dy]))
        parts.append(rgb)
        valid = ok if valid is None else valid & ok
    return (torch.cat(parts) * valid).numpy(), valid.numpy()


def oracle_cache(demo: Path, dest: Path) -> None:
    """Copy the pretrained run's cache entries with their features replaced by the orthophoto's pixels,
    standardised per channel over the train entries' valid cells (the neural maps' features spread ~0.7,
    the pixels ~0.05: Adam's first steps would otherwise barely move the head on them)."""
    reader = DatasetReader(demo / "data")
    entries = []
    for src in sorted((demo / "finetune-pretrained" / "features").glob("*/*.npz")):
        with np.load(src, allow_pickle=False) as z:
            a = {k: z[k] for k in z.files if k != "content_digest"}
        pixels, a["valid"] = orthophoto_features(reader, str(a["segment"]), Tile.from_array(a["tile"]))
        entries.append((src, a, pixels))
    train = np.concatenate([p[:, a["valid"]] for src, a, p in entries if src.parent.name == "train"], 1)
    mean, std = train.mean(1)[:, None, None], train.std(1)[:, None, None] + 1e-6
    for src, a, pixels in entries:
        feats = np.zeros_like(a["features"], dtype=np.float32)
        feats[: len(pixels)] = (pixels - mean) / std * a["valid"]
        a["features"] = feats.astype(np.float16)
        save_npz(dest / src.parent.name / src.name, compressed=False, content_digest=np.array(content_digest(a)), **a)


def run(demo: Path, out: Path, name: str, cache: Path, steps: int, fraction: float) -> dict:
    run = FinetuneRun(out / name)
    if not run.complete:
        opts = FinetuneConfig.preset("cpu", max_steps=steps, max_minutes=None, train_fraction=fraction, progress=False)
        print(f"+ finetune {name} ({steps} steps)", flush=True)
        finetune(demo / "data", demo / "pretrain", run.root, opts, features_dir=cache)
    return run.report()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--demo", type=Path, required=True, help="a finished `snapseg demo` folder")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--steps", type=int, default=300)
    a = ap.parse_args()
    fraction = float(FinetuneRun(a.demo / "finetune-pretrained").report()["train_fraction"])
    maps, pixels = a.out / "features-neural-map", a.out / "features-orthophoto"
    if not maps.is_dir():
        shutil.copytree(a.demo / "finetune-pretrained" / "features", maps)
    if not pixels.is_dir():
        oracle_cache(a.demo, pixels)
    reports = {
        "neural-map": run(a.demo, a.out, "neural-map", maps, a.steps, fraction),
        "orthophoto": run(a.demo, a.out, "orthophoto", pixels, a.steps, fraction),
    }
    trivial = reports["neural-map"]["trivial"]
    print("\n| class | support | AP neural map | AP orthophoto | AP trivial |\n|---|---:|---:|---:|---:|")
    for c in CLASSES:
        aps = [r["classes"][c]["ap"] for r in reports.values()]
        sup = reports["neural-map"]["classes"][c]["support"]
        print(f"| {c} | {sup} | {aps[0]:.3f} | {aps[1]:.3f} | {trivial['classes'][c]['ap']:.3f} |")
    for name, r in reports.items():
        o, h = r["calibrated"]["object"], r["headline"]
        print(
            f"{name}: mean AP {h['mean_ap']:.3f}, calibrated mean F1 {h['calibrated_mean_f1']:.3f}; objects at "
            f"calibrated thresholds: precision {o['mean_precision']:.3f}, F1 {o['mean_f1']:.3f}"
        )


if __name__ == "__main__":
    main()
