"""Prediction with a trained head: per-tile surface and object maps, the object thresholds calibrated on the
val maps, the predictions folder of a test split, and the head's own files (head.safetensors + head.json).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from snapseg.data.classes import NO_SURFACE
from snapseg.data.outputs import FinetuneRun
from snapseg.infra.atomic import atomic_dir, atomic_path, read_json, save_npz, write_json
from snapseg.infra.errors import InputError

from .datamodule import CachedTileDataset
from .head import HeadConfig, SemanticHead
from .metrics import SemanticMetrics
from .thresholds import ObjectThresholds, read_thresholds

HEAD_FORMAT = "snapseg.finetune.head"
HEAD_VERSION = 2  # 2: object_thresholds (a version-1 head loads with 0.5 for every class)


@torch.no_grad()
def predict_tile(
    head: SemanticHead, features: np.ndarray, valid: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Neural map (C, R, W) + validity (R, W) -> surface (R, W) uint8 (argmax of the logits, 255 where the map
    is invalid), surface_probs (R, W, 5) float16 (softmax) and object_probs (R, W, 5) float16 (sigmoid), both 0
    where invalid. Objects are thresholded by the caller (:meth:`ObjectThresholds.apply` on these float16
    values, so the saved files reproduce every decision)."""
    dev = next(head.parameters()).device
    f = torch.from_numpy(features.astype(np.float32))[None].to(dev)
    v = torch.from_numpy(valid)[None].to(dev)
    s_logits, o_logits = head(f, v)
    v = v[0].cpu()
    surface = s_logits[0].argmax(0).cpu().to(torch.uint8)
    surface[~v] = NO_SURFACE
    keep = v[..., None]
    surface_probs = torch.softmax(s_logits[0].float(), 0).cpu().permute(1, 2, 0) * keep
    object_probs = torch.sigmoid(o_logits[0].float()).cpu().permute(1, 2, 0) * keep
    return surface.numpy(), surface_probs.half().numpy(), object_probs.half().numpy()


def predict_objects(object_probs: np.ndarray, valid: np.ndarray, thresholds: ObjectThresholds) -> np.ndarray:
    """(R, W, 5) probabilities + (R, W) map validity -> (R, W, 5) bool objects at ``thresholds`` (False where
    invalid): the predicted object map a user gets."""
    return thresholds.apply(object_probs) & valid[..., None]


def calibrate(head: SemanticHead, val: CachedTileDataset) -> ObjectThresholds:
    """The object thresholds of maximum F1 on the scored cells of the val tiles (:mod:`finetune.thresholds`),
    from the float16 probabilities :func:`predict_tile` gives. No val tile: 0.5 for every class."""
    if not len(val):
        return ObjectThresholds.default()
    was_training = head.training
    head.eval()
    scores, labels = [], []
    for t in val.tiles:
        _, _, object_probs = predict_tile(head, t.features, t.valid)
        _, valid_objects = t.scored()
        scores.append(object_probs[valid_objects])
        labels.append(t.objects[valid_objects])
    head.train(was_training)
    return ObjectThresholds.fit(torch.from_numpy(np.concatenate(scores)), torch.from_numpy(np.concatenate(labels)))


def write_predictions(
    head: SemanticHead, test: CachedTileDataset, out_dir: Path, thresholds: ObjectThresholds | None = None
) -> SemanticMetrics:
    """One NPZ per test tile (``<key>.npz``) in a folder swapped in atomically; returns the metrics
    accumulated from exactly the arrays written (object instances included). Objects are at ``thresholds``
    (None: 0.5)."""
    thresholds = thresholds or ObjectThresholds.default()
    metrics = SemanticMetrics(thresholds)
    was_training = head.training
    head.eval()
    with atomic_dir(out_dir) as tmp:
        for t in test.tiles:
            surface, surface_probs, object_probs = predict_tile(head, t.features, t.valid)
            valid, valid_objects = t.scored()
            arrays = dict(
                surface=surface,
                objects=predict_objects(object_probs, t.valid, thresholds),
                surface_probs=surface_probs,
                object_probs=object_probs,
                gt_surface=t.surface,
                gt_objects=t.objects,
                valid=valid,
                valid_objects=valid_objects,
                map_valid=t.valid,
                observed=t.observed,
                tile=t.tile.to_array(),
                segment=np.array(t.segment),
                tile_id=np.array(t.tile_id),
            )
            save_npz(tmp / f"{t.key}.npz", **arrays)
            metrics.update(surface, surface_probs, t.surface, valid, object_probs, t.objects, valid_objects, t.tile)
    head.train(was_training)
    return metrics


def save_head(run: FinetuneRun, head: SemanticHead, info: dict) -> None:
    """head.safetensors (the head's weights), then head.json: its format, config and ``info`` (the run's
    options, mapper, class weights, object thresholds, tiles, steps, validation history)."""
    with atomic_path(run.head_weights) as tmp:
        save_file({k: v.detach().cpu().contiguous() for k, v in head.state_dict().items()}, str(tmp))
    write_json(run.head_file, {"format": HEAD_FORMAT, "version": HEAD_VERSION, "config": head.config.to_dict(), **info})


def load_head(run: Path) -> tuple[SemanticHead, ObjectThresholds, dict]:
    """A fine-tuning run's head (``run/head.json`` + ``run/head.safetensors``, eval mode) -> (head, its object
    thresholds, the head.json document). A head saved without thresholds loads at 0.5 (a one-line note); a
    thresholds entry that does not match the head's object classes is an InputError."""
    files = FinetuneRun(Path(run))
    doc = read_json(files.head_file)
    if doc.get("format") != HEAD_FORMAT:
        raise InputError(files.head_file, f"not a {HEAD_FORMAT} file")
    thresholds = read_thresholds(doc, files.head_file)
    head = SemanticHead(HeadConfig.from_json(doc["config"]))
    try:
        head.load_state_dict(load_file(files.head_weights))
    except (OSError, RuntimeError) as e:
        raise InputError(files.head_weights, f"not this head's weights: {e}") from None
    return head.eval(), thresholds, doc
