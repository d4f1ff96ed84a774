"""The frozen-prefix cache: cached maps and queries equal uncached ones (to float16 rounding), hits equal misses
bit for bit, a folder is shared between caches, damaged or foreign entries are never read, and changed weights
or images are new keys."""

from __future__ import annotations

import logging

import pytest
import torch

from helpers.model_scene import aerial_for, make_views, scene
from snapseg.model import MapperConfig, NeuralMapper
from snapseg.model.frozen_cache import FrozenPrefixCache

# ground-level Lite0 frozen up to its first stage (the rest trains on top of the cached prefix); aerial frozen whole
CFG = MapperConfig.preset(
    "tiny",
    backbone="efficientnet_lite0",
    backbone_weights="imagenet",
    backbone_frozen_stages=2,
    aerial_backbone="efficientnet_lite0",
    aerial_weights="imagenet",
    aerial_frozen_stages=4,
    aerial_levels=3,
    cell=0.5,
)


@pytest.fixture(scope="module")
def mapper() -> NeuralMapper:
    return NeuralMapper.fresh(CFG, seed=0).eval()


def _map_and_query(mapper: NeuralMapper, cache: FrozenPrefixCache | None):
    tile, views = scene()
    mapper.use_frozen_cache(cache)
    try:
        with torch.no_grad():
            nm = mapper.build_map(tile, views, aerial_for(tile))
            q = mapper.build_query(make_views([views.world_T_cam.matrix()[0].numpy()], seed=1))
    finally:
        mapper.use_frozen_cache(None)
    return nm, q


def test_cached_maps_and_queries_equal_uncached_ones(mapper):
    ref_map, ref_q = _map_and_query(mapper, None)
    cache = FrozenPrefixCache()
    first_map, first_q = _map_and_query(mapper, cache)
    assert cache.stats.misses > 0 and cache.stats.hits == 0
    again_map, again_q = _map_and_query(mapper, cache)
    assert cache.stats.hits == cache.stats.misses  # every image of the second pass came from the cache
    # a hit gives exactly what the miss gave (misses are rounded through float16 too)
    assert torch.equal(first_map.features, again_map.features) and torch.equal(first_q.features, again_q.features)
    # and float16 rounding of the prefix moves the map by well under 1% of its scale
    for got, ref in ((first_map.features, ref_map.features), (first_q.features, ref_q.features)):
        assert (got - ref).abs().max() <= 1e-2 * ref.abs().max()
    assert torch.equal(first_map.valid, ref_map.valid)
    for name in ("streetview", "aerial"):
        assert (first_map.planes[name][0] - ref_map.planes[name][0]).abs().max() > 0  # the cache was used


def test_gradients_flow_through_the_trainable_units_on_a_cached_prefix(mapper):
    tile, views = scene()
    mapper.use_frozen_cache(FrozenPrefixCache())
    try:
        for _ in range(2):  # a miss, then a hit
            mapper.zero_grad()
            mapper.build_map(tile, views, aerial_for(tile)).features.square().sum().backward()
            net = mapper.image_encoder.backbone
            assert net._blocks[3]._bn1.weight.grad.abs().sum() > 0
            assert all(p.grad is None for p in net._blocks[0].parameters())
    finally:
        mapper.use_frozen_cache(None)


def test_a_folder_is_shared_and_damaged_or_foreign_entries_are_rebuilt(mapper, tmp_path, caplog):
    ref_map, _ = _map_and_query(mapper, FrozenPrefixCache(tmp_path))
    files = sorted(tmp_path.rglob("*.safetensors"))
    assert len(files) == 5  # 3 map views, the aerial crop, the query
    second = FrozenPrefixCache(tmp_path)
    got, _ = _map_and_query(mapper, second)
    assert second.stats.misses == 0 and second.stats.hits == len(files)
    assert torch.equal(got.features, ref_map.features)
    # flip bytes inside one entry's tensors, truncate another, put a third under a foreign key's name
    raw = bytearray(files[0].read_bytes())
    raw[-10:] = bytes(255 - b for b in raw[-10:])
    files[0].write_bytes(bytes(raw))
    files[1].write_bytes(files[1].read_bytes()[:50])
    files[2].write_bytes(files[3].read_bytes())
    third = FrozenPrefixCache(tmp_path)
    with caplog.at_level(logging.WARNING, logger="snapseg"):
        got, _ = _map_and_query(mapper, third)
    assert third.stats.rebuilt == 3 and third.stats.misses == 3
    assert torch.equal(got.features, ref_map.features)
    warnings = [r.getMessage() for r in caplog.records if "damaged frozen-prefix cache entry" in r.getMessage()]
    assert len(warnings) == 3 and all(str(tmp_path) in w and "\n" not in w for w in warnings)
    assert any("checksum" in w for w in warnings) and any("another key" in w for w in warnings)
    fourth = FrozenPrefixCache(tmp_path)  # the rebuilt entries were rewritten whole
    _map_and_query(mapper, fourth)
    assert fourth.stats.rebuilt == 0 and fourth.stats.misses == 0


def test_changed_weights_or_images_are_other_keys(mapper):
    runner = mapper.image_encoder.prefix
    image = torch.rand(3, 48, 64)
    before = runner.digest()
    key = FrozenPrefixCache.key(before, image)
    changed = image.clone()
    changed[0, 0, 0] += 1 / 255
    assert FrozenPrefixCache.key(before, changed) != key
    assert FrozenPrefixCache.key(before, image[:, :40]) != key  # another resolution
    other = NeuralMapper.fresh(CFG, seed=0)
    with torch.no_grad():
        other.image_encoder.backbone._blocks[0]._bn1.running_mean[0] += 1e-3  # a frozen buffer
    assert other.image_encoder.prefix.digest() != before
    with torch.no_grad():
        other.image_encoder.backbone._blocks[0]._bn1.running_mean[0] -= 1e-3
    assert other.image_encoder.prefix.digest() == before
    with torch.no_grad():
        other.image_encoder.backbone._blocks[3]._bn1.weight[0] += 1  # a trainable unit: the prefix is the same
    assert other.image_encoder.prefix.digest() == before


def test_memory_is_bounded():
    cache = FrozenPrefixCache(memory_bytes=3 * 1000 * 2)
    for i in range(5):
        cache.put(str(i), [torch.zeros(1000, dtype=torch.float16)])
    assert [cache.get(str(i)) is not None for i in range(5)] == [False, False, True, True, True]
