"""Independent numpy recomputation of the fine-tuning report from its predictions/*.npz files."""

import numpy as np

from snapseg.data.classes import CLASSES, NO_SURFACE, OBJECT_CLASSES, SURFACE_CLASSES


def recompute(pred_dir, calibrated: bool = False):
    """Independent numpy recomputation of every class entry from the prediction files: objects at the paper's
    0.5 (saved probability > 0.5), or ``calibrated`` (the saved objects, at the calibrated thresholds)."""
    tp = dict.fromkeys(CLASSES, 0)
    fp, fn = dict(tp), dict(tp)
    for p in sorted(pred_dir.glob("*.npz")):
        z = np.load(p, allow_pickle=False)
        v, vo = z["valid"], z["valid_objects"]
        assert not (v & (z["gt_surface"] == NO_SURFACE)).any() and not (v & ~vo).any()
        for k, name in enumerate(SURFACE_CLASSES):
            g, q = z["gt_surface"][v] == k, z["surface"][v] == k
            tp[name] += int((g & q).sum())
            fp[name] += int((~g & q).sum())
            fn[name] += int((g & ~q).sum())
        for k, name in enumerate(OBJECT_CLASSES):
            q = z["objects"][..., k] if calibrated else z["object_probs"][..., k].astype(np.float32) > 0.5
            g, q = z["gt_objects"][..., k][vo], q[vo]
            tp[name] += int((g & q).sum())
            fp[name] += int((~g & q).sum())
            fn[name] += int((g & ~q).sum())
    out = {}
    for name in CLASSES:
        s = tp[name] + fn[name]
        out[name] = {
            "tp": tp[name],
            "fp": fp[name],
            "fn": fn[name],
            "support": s,
            "recall": tp[name] / s if s else None,
            "precision": tp[name] / (tp[name] + fp[name]) if tp[name] + fp[name] else None,
            "iou": tp[name] / (tp[name] + fp[name] + fn[name]) if s else None,
            "f1": 2 * tp[name] / (2 * tp[name] + fp[name] + fn[name]) if s else None,
        }
    return out
