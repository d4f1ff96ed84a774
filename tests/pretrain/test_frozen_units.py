"""Frozen means frozen: after `pretrain` and `finetune --from-scratch` (their real entry points), every parameter
and buffer of a frozen backbone unit, and every BatchNorm statistic under ``norm="frozen"``, is bit-identical to
the ImageNet wheel's, while the units that train did change. Their outputs, cached, give the same losses."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from helpers.pretrain_scene import write_dataset
from pretrain.config import PretrainConfig
from pretrain.datamodule import MapDataset
from pretrain.module import PretrainModule
from pretrain.train import train
from snapseg.model import MapperConfig, NeuralMapper
from snapseg.model.frozen_cache import FrozenPrefixCache

pytestmark = [pytest.mark.slow, pytest.mark.usefixtures("one_thread")]

# stem + first stage of the ground-level Lite0 frozen; its later stages train (affine BatchNorm weights
# included, statistics fixed); the aerial Lite0 frozen whole
MAPPER = dict(
    backbone="efficientnet_lite0",
    backbone_weights="imagenet",
    backbone_frozen_stages=2,
    aerial_backbone="efficientnet_lite0",
    aerial_weights="imagenet",
    aerial_frozen_stages=4,  # the stem and 3 stages: strides 2, 4, 8
    aerial_levels=3,
)
FROZEN_PREFIXES = (  # the mapper's state-dict keys of the frozen units
    "image_encoder.backbone._conv_stem.",
    "image_encoder.backbone._bn0.",
    "image_encoder.backbone._blocks.0.",
    "aerial.encoder.backbone.",
)
STATS = ("running_mean", "running_var", "num_batches_tracked")


def _frozen(key: str) -> bool:
    return key.startswith(FROZEN_PREFIXES) or (".backbone." in key and key.endswith(STATS))


def _assert_frozen_kept(start: dict[str, torch.Tensor], end: dict[str, torch.Tensor]) -> None:
    frozen = [k for k in start if _frozen(k)]
    changed = [k for k in frozen if not torch.equal(start[k], end[k])]
    assert len(frozen) > 100 and not changed, f"{len(changed)} frozen tensors changed, e.g. {changed[:3]}"
    trained = [k for k in start if not _frozen(k) and not torch.equal(start[k], end[k])]
    # the test is not vacuous: the decoder and the unfrozen stages' BatchNorm weights did train
    assert any(k.startswith("image_encoder.decoder.") for k in trained)
    assert "image_encoder.backbone._blocks.3._bn1.weight" in trained


def test_pretrain_keeps_frozen_units_and_statistics(tmp_path: Path) -> None:
    data = write_dataset(tmp_path / "ds")
    cfg = PretrainConfig.preset("tiny", mapper=MapperConfig.preset("tiny", **MAPPER), max_steps=4, val_every_steps=2)
    start = NeuralMapper.fresh(cfg.mapper, cfg.seed).state_dict()
    result = train(data, tmp_path / "run", cfg, progress=False)
    assert result.trainer.global_step == 4
    for weights in ("mapper.safetensors", "last/mapper.safetensors"):
        _assert_frozen_kept(start, load_file(str(tmp_path / "run" / weights)))
    assert len(list((tmp_path / "run" / "frozen-cache").rglob("*.safetensors"))) > 0  # the default cache folder


def test_cached_and_uncached_losses_agree(tmp_path: Path) -> None:
    data = write_dataset(tmp_path / "ds")
    cfg = PretrainConfig.preset("tiny", mapper=MapperConfig.preset("tiny", **MAPPER))
    module = PretrainModule(cfg)
    examples = [MapDataset(data, "train", cfg, train=False)[i] for i in range(2)]

    def losses(cache: FrozenPrefixCache | None) -> list[float]:
        module.mapper.use_frozen_cache(cache)
        out = []
        for ex in examples:
            g = torch.Generator().manual_seed(0)
            loss, _ = module.objective(module.mapper, ex, train=False, generator=g)
            out.append(float(loss))
        return out

    with torch.no_grad():
        plain, cache = losses(None), FrozenPrefixCache()
        cold = losses(cache)
        misses = cache.stats.misses
        warm = losses(cache)
    assert misses > 0 and cache.stats.misses == misses  # the second pass read every image from the cache
    assert cold == warm
    # float16 rounding of the prefix moves the similarities a little, and with them the RANSAC samples drawn:
    # measured 1.3e-3 relative at most
    assert cold == pytest.approx(plain, rel=5e-3)


def test_finetune_from_scratch_keeps_frozen_units_and_statistics(tmp_path: Path, monkeypatch) -> None:
    import finetune.pipeline as pipeline
    from finetune.config import FinetuneConfig
    from rasterize.dataset_mode import rasterize_dataset
    from snapseg.synth import generate

    data = generate(tmp_path / "city", preset="tiny", segments=3, seed=0)
    rasterize_dataset(data, progress=False)
    NeuralMapper.fresh(MapperConfig.preset("tiny", **MAPPER), seed=1).save(tmp_path / "mapper")
    seen = {}
    load = pipeline.load_mapper

    def spy(*args, **kwargs):
        seen["mapper"] = mapper = load(*args, **kwargs)
        seen["start"] = {k: v.clone() for k, v in mapper.state_dict().items()}
        return mapper

    monkeypatch.setattr(pipeline, "load_mapper", spy)
    opts = FinetuneConfig(mode="scratch", max_steps=3, val_every=3, batch_size=1, hidden=8, progress=False)
    pipeline.finetune(data, tmp_path / "mapper", tmp_path / "ft", opts)
    _assert_frozen_kept(seen["start"], seen["mapper"].state_dict())
