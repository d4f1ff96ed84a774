"""Stitched large-area maps (localize.stitch, `snapseg map`): cell-wise max of the tile maps on a north-up grid,
crops back to tiles, the map files, and localization against a stitched map."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from scipy.ndimage import map_coordinates

from helpers.localize_fakes import snapseg_cli, tiny_city
from localize.stitch.build import MapConfig
from localize.stitch.files import load_stitched, map_meta, save_stitched
from localize.stitch.grid import WorldGrid, crop_tile, sample_cells, stitch
from localize.stitch.localize import StitchedMapper
from snapseg.geo.georef import Georef
from snapseg.geo.tiles import Tile
from snapseg.infra.errors import InputError
from snapseg.model import NeuralMap

C = 5


def _map(tile: Tile, seed: int, invalid: float = 0.15, smooth: bool = False) -> NeuralMap:
    g = torch.Generator().manual_seed(seed)
    rows, cols = tile.shape
    if smooth:
        f = torch.nn.functional.interpolate(
            torch.randn(1, C, rows // 2 + 1, cols // 2 + 1, generator=g),
            size=(rows, cols),
            mode="bilinear",
            align_corners=False,
        )[0]
    else:
        f = torch.randn(C, rows, cols, generator=g)
    valid = torch.rand(rows, cols, generator=g) >= invalid
    f = f * valid
    return NeuralMap(f, valid, f.clone(), tile)


def _reference(maps: list[NeuralMap], grid: WorldGrid) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Independent of the bilinear code: each grid cell centre -> the cell of every tile containing it
    (Tile.world_to_cell); the max over the valid ones. Also returns how many valid tiles each cell has."""
    xy = grid.cell_centers()
    best = torch.full((C, *grid.shape), -math.inf)
    count = torch.zeros(grid.shape, dtype=torch.long)
    for m in maps:
        row, col, inside = m.tile.world_to_cell(xy)
        row, col = np.clip(row, 0, m.tile.shape[0] - 1), np.clip(col, 0, m.tile.shape[1] - 1)
        ok = torch.as_tensor(inside) & m.valid[row, col]
        vals = m.features[:, row, col]
        best = torch.where(ok[None], torch.maximum(best, vals), best)
        count += ok.long()
    valid = count > 0
    return best.masked_fill(~valid[None], 0.0), valid, count


# Axis-aligned tiles on a 0.5 m grid (edges on multiples of the cell): A and B overlap, C (yaw 90 deg) overlaps B,
# D (yaw 180 deg) stands alone.
A = Tile(10.0, 5.0, 0.0, length=8.0, width=4.0, cell=0.5)
B = Tile(13.0, 6.0, 0.0, length=8.0, width=4.0, cell=0.5)
Cq = Tile(17.5, 5.0, math.pi / 2, length=8.0, width=4.0, cell=0.5)
D = Tile(30.0, -2.0, math.pi, length=6.0, width=3.0, cell=0.5)
ALIGNED = [A, B, Cq, D]


def test_grid_covers_the_tiles_with_its_corner_on_the_cell_lattice():
    g = WorldGrid.covering(ALIGNED, 0.5)
    assert (g.x0, g.y0) == (6.0, 9.0)  # A's left edge, C's top edge
    assert (g.cols, g.rows) == (round((33.0 - 6.0) / 0.5), round((9.0 - (-3.5)) / 0.5))
    assert np.allclose(g.world_to_grid(g.cell_centers())[0, 0], [0.5, 0.5])
    rot = Tile(0.3, 0.1, 0.4, length=8.0, width=4.0, cell=0.2)
    g = WorldGrid.covering([rot], 0.2)
    assert abs(g.x0 / 0.2 - round(g.x0 / 0.2)) < 1e-9 and abs(g.y0 / 0.2 - round(g.y0 / 0.2)) < 1e-9
    corners = rot.tile_to_world(np.array([[-4.0, -2.0], [4.0, -2.0], [4.0, 2.0], [-4.0, 2.0]]))
    uv = g.world_to_grid(corners)
    assert (uv >= -1e-9).all() and (uv[:, 0] <= g.cols + 1e-9).all() and (uv[:, 1] <= g.rows + 1e-9).all()


def test_stitched_map_is_each_tile_alone_and_the_max_where_tiles_overlap():
    maps = [_map(t, i) for i, t in enumerate(ALIGNED)]
    st = stitch(maps)
    ref_f, ref_v, count = _reference(maps, st.grid)
    assert torch.equal(st.valid, ref_v)
    assert torch.equal(st.features, ref_f)  # exact: axis-aligned tiles on the grid read their cells, no interpolation
    assert (count == 2).sum() > 20 and (count == 1).sum() > 100  # both cases are exercised
    # non-overlapping cells: the one tile's own value; overlapping cells: the max of the two, which differs from
    # either tile alone somewhere
    xy = st.grid.cell_centers()
    alone = []
    for m in maps:
        row, col, inside = m.tile.world_to_cell(xy)
        row, col = np.clip(row, 0, m.tile.shape[0] - 1), np.clip(col, 0, m.tile.shape[1] - 1)
        ok = torch.as_tensor(inside) & m.valid[row, col]
        one = ok & (count == 1)
        assert torch.equal(st.features[:, one], m.features[:, row, col][:, one])
        alone.append((ok, m.features[:, row, col]))
    both = count == 2
    (oka, fa), (okb, fb) = alone[0], alone[1]
    ab = both & oka & okb
    assert ab.sum() > 0 and torch.equal(st.features[:, ab], torch.maximum(fa, fb)[:, ab])
    assert not torch.equal(st.features[:, ab], fa[:, ab]) and not torch.equal(st.features[:, ab], fb[:, ab])


def test_a_rotated_tile_is_resampled_bilinearly():
    tile = Tile(3.1, -2.2, 0.37, length=8.0, width=4.0, cell=0.25)
    m = _map(tile, 7, invalid=0.0, smooth=True)
    grid = WorldGrid.covering([tile], 0.2)  # another cell than the tile's
    st = stitch([m], grid)
    xy = grid.cell_centers()
    _, _, inside = tile.world_to_cell(xy)
    assert torch.equal(st.valid, torch.as_tensor(inside))
    uv = tile.tile_to_grid(tile.world_to_tile(xy))
    want = np.stack(
        [
            map_coordinates(
                m.features[c].numpy().astype(np.float64), [uv[..., 1] - 0.5, uv[..., 0] - 0.5], order=1, mode="nearest"
            )
            for c in range(C)
        ]
    )
    got = st.features.numpy()
    assert np.abs(got[:, inside] - want[:, inside]).max() < 1e-5
    assert (got[:, ~inside] == 0).all()


def test_invalid_cells_never_bleed_into_valid_ones():
    tile = Tile(0.0, 0.0, 0.6, length=6.0, width=4.0, cell=0.5)
    g = torch.Generator().manual_seed(3)
    valid = torch.rand(tile.shape, generator=g) > 0.3
    m = NeuralMap(torch.full((C, *tile.shape), 5.0) * valid, valid, torch.zeros(C, *tile.shape), tile)
    st = stitch([m], WorldGrid.covering([tile], 0.2))
    assert st.valid.any() and (~st.valid).any()
    assert torch.allclose(st.features[:, st.valid], torch.tensor(5.0), atol=1e-5)
    # validity is the nearest source cell's
    row, col, inside = tile.world_to_cell(st.grid.cell_centers())
    row, col = np.clip(row, 0, tile.shape[0] - 1), np.clip(col, 0, tile.shape[1] - 1)
    assert torch.equal(st.valid, torch.as_tensor(inside) & valid[row, col])


def test_crop_gives_back_each_tiles_map_on_its_cells():
    maps = [_map(t, i) for i, t in enumerate(ALIGNED)]
    st = stitch(maps)
    ref_f, ref_v, count = _reference(maps, st.grid)
    for m in maps:
        f, v = crop_tile(st, m.tile)
        assert f.shape == m.features.shape and v.shape == m.valid.shape
        # the stitched value at each of the tile's cells (exact), i.e. the tile's own map where it is alone
        uv = st.grid.world_to_grid(m.tile.cell_centers("world"))
        r, c = np.floor(uv[..., 1]).astype(int), np.floor(uv[..., 0]).astype(int)
        assert torch.equal(v, ref_v[r, c]) and torch.equal(f, ref_f[:, r, c])
        alone = m.valid & (count[r, c] == 1)
        assert alone.sum() > 0 and torch.equal(f[:, alone], m.features[:, alone])
    # a tile half off the grid: invalid there
    off = Tile(A.cx - 4.0, A.cy, 0.0, length=8.0, width=4.0, cell=0.5)
    f, v = crop_tile(st, off)
    assert not v[:, :8].any() and torch.equal(v[:, 8:], crop_tile(st, A)[1][:, :8])


def test_crop_of_a_rotated_tile_is_bilinear_on_the_grid():
    big = Tile(0.0, 0.0, 0.0, length=20.0, width=20.0, cell=0.5)
    st = stitch([_map(big, 1, invalid=0.0, smooth=True)])
    small = Tile(1.0, -0.5, 0.8, length=6.0, width=3.0, cell=0.2)
    f, v = crop_tile(st, small)
    assert v.all()
    uv = st.grid.world_to_grid(small.cell_centers("world"))
    want = np.stack(
        [
            map_coordinates(
                st.features[c].numpy().astype(np.float64), [uv[..., 1] - 0.5, uv[..., 0] - 0.5], order=1, mode="nearest"
            )
            for c in range(C)
        ]
    )
    assert np.abs(f.numpy() - want).max() < 1e-5


def test_sample_cells_reads_cell_centres_exactly_and_clamps_at_the_border():
    f = torch.arange(12.0).reshape(1, 3, 4)
    v = torch.ones(3, 4, dtype=torch.bool)
    got, ok = sample_cells(f, v, np.array([[0.5, 0.5], [3.5, 2.5], [0.1, 0.1], [1.0, 0.5], [4.0, 1.0], [-0.1, 1.0]]))
    assert got[0, :4].tolist() == [0.0, 11.0, 0.0, 0.5] and ok.tolist() == [True, True, True, True, False, False]


def test_map_files_round_trip(tmp_path):
    maps = [_map(t, i) for i, t in enumerate(ALIGNED)]
    st = stitch(maps)
    georef = Georef("EPSG:32633", (500000.0, 5000000.0, 30.0))
    tiles = [{"segment": "s", "tile": str(i)} for i in range(len(maps))]
    st.meta = map_meta(
        st.grid, georef, C, "multi", tiles, {"digest": "abc", "config": {}}, int(st.valid.sum()), "name", "test"
    )
    save_stitched(tmp_path, st)
    back = load_stitched(tmp_path)
    assert back.grid == st.grid and torch.equal(back.valid, st.valid)
    assert torch.equal(back.features, st.features.half().float())
    assert back.meta == json.loads(json.dumps(st.meta)) and back.meta["format"] == "snapseg.stitched_map"
    # the CRS origin is the local origin plus the dataset origin
    assert back.meta["origin_local"] == [st.grid.x0, st.grid.y0] == [6.0, 9.0]
    assert back.meta["origin_crs"] == [500006.0, 5000009.0] and back.meta["crs"] == "EPSG:32633"
    assert back.meta["shape"] == [st.grid.rows, st.grid.cols] and back.meta["cell"] == 0.5
    from safetensors.torch import load_file

    raw = load_file(str(tmp_path / "map.safetensors"))
    assert raw["features"].dtype == torch.float16 and raw["valid"].dtype == torch.bool
    assert raw["features"].shape == (C, st.grid.rows, st.grid.cols)
    from snapseg.data.images import read_image

    png = read_image(tmp_path / "preview.png")
    assert png.shape == (st.grid.rows, st.grid.cols, 3)
    assert (png[~st.valid.numpy()] == 0).all() and png[st.valid.numpy()].std() > 10
    # north up: the preview's first row is the grid's top (largest y), which holds C's top edge only
    assert st.valid[0].any() and png[0].any()


def test_unreadable_map_folders_are_refused(tmp_path):
    with pytest.raises(InputError, match="no stitched map"):
        load_stitched(tmp_path)
    (tmp_path / "map.json").write_text(json.dumps({"format": "other"}))
    with pytest.raises(InputError, match="not a stitched map"):
        load_stitched(tmp_path)
    st = stitch([_map(A, 0)])
    st.meta = map_meta(st.grid, Georef(), C, "multi", [], {}, 0)
    save_stitched(tmp_path, st, preview=False)
    (tmp_path / "map.safetensors").write_bytes(b"junk")
    with pytest.raises(InputError, match="unreadable"):
        load_stitched(tmp_path)


def test_map_options_are_checked():
    with pytest.raises(ValueError):
        MapConfig(modality="lidar")
    with pytest.raises(ValueError):
        MapConfig(cell=0.0)


# --- with a real mapper, through the command line ----------------------------------------------------------
@pytest.fixture(scope="module")
def city(tmp_path_factory):
    return tiny_city(tmp_path_factory.mktemp("city"), tmp_path_factory.mktemp("run"), fresh=True)


def test_snapseg_map_writes_the_stitched_map_of_the_splits_tiles(city, tmp_path):
    from localize.evaluate import EvalPlan, tile_maps
    from snapseg.data.dataset import DatasetReader
    from snapseg.model import NeuralMapper

    data, run, split = city
    out = tmp_path / "map"
    assert snapseg_cli("map", data, run, out, "--split", split, "--modality", "aerial") == 0
    assert {p.name for p in out.iterdir()} == {"map.safetensors", "map.json", "preview.png", "map.yaml"}
    meta = json.loads((out / "map.json").read_text())
    reader = DatasetReader(data)
    want = [(s.id, t.id) for s in reader.segments(split) for t in s.tiles]
    assert [(t["segment"], t["tile"]) for t in meta["tiles"]] == want
    mapper = NeuralMapper.load(run).eval()
    from localize.stitch.build import mapper_digest

    assert meta["mapper"]["digest"] == mapper_digest(mapper) and meta["modality"] == "aerial"
    assert meta["cell"] == reader.segment(want[0][0]).tile(want[0][1]).tile.cell
    # the same maps as localization builds them, stitched
    plan = EvalPlan(variants=["aerial"], split=split)
    maps = [tile_maps(reader, mapper, plan, s, t, torch.device("cpu")).maps["aerial"][0] for s, t in want]
    st = load_stitched(out)
    ref = stitch(maps)
    assert st.grid == ref.grid and torch.equal(st.valid, ref.valid)
    assert torch.allclose(st.features, ref.features, atol=2e-3 * ref.features.abs().max())  # float16
    assert snapseg_cli("map", data, run, out, "--split", split) == 2  # exists
    assert snapseg_cli("map", data, run, tmp_path / "x", "--split", split, "--segments", "nope") == 2
    assert snapseg_cli("map", data, run, tmp_path / "y", "--split", split, "--max-gigabytes", "1e-6") == 2


def test_stitched_mapper_crops_instead_of_building(city, tmp_path):
    from snapseg.data.dataset import DatasetReader
    from snapseg.model import MapperConfig, NeuralMapper

    data, run, split = city
    reader = DatasetReader(data)
    mapper = NeuralMapper.load(run).eval()
    from localize.stitch.build import build_stitched

    st = build_stitched(reader, mapper, MapConfig(split=split, modality="multi", map_views=2))
    wrapped = StitchedMapper(mapper, st)
    seg = reader.segments(split)[0]
    tile = seg.tiles[0].tile
    with pytest.raises(ValueError, match="variant"):
        wrapped.build_map(tile, None, object())
    from localize.evaluate import EvalPlan, tile_maps

    tm = tile_maps(
        reader,
        wrapped,
        EvalPlan(variants=["multi"], split=split, map_views=2),
        seg.id,
        seg.tiles[0].id,
        torch.device("cpu"),
    )
    nm = tm.maps["multi"][0]
    f, v = crop_tile(st, tile)
    assert torch.equal(nm.features, f) and torch.equal(nm.valid, v)
    assert torch.allclose(nm.matching, mapper.match(f.permute(1, 2, 0), v).permute(2, 0, 1))
    assert wrapped.config is mapper.config
    with pytest.raises(InputError, match="another mapper"):
        StitchedMapper(NeuralMapper.fresh(MapperConfig.preset("tiny"), 1), st)


def test_localize_against_a_stitched_map(city, tmp_path, capsys):
    from snapseg.data.dataset import DatasetReader

    data, run, split = city
    mapdir = tmp_path / "map"
    assert snapseg_cli("map", data, run, mapdir, "--split", split, "--modality", "aerial", "--no-preview") == 0
    out = tmp_path / "loc"
    assert (
        snapseg_cli(
            "localize",
            data,
            run,
            out,
            "--split",
            split,
            "--stitched",
            str(mapdir),
            "--num-poses",
            "200",
            "--coarse-to-fine",
            "--max-queries",
            "2",
            "--figures",
            "0",
            "--chance-draws",
            "0",
        )
        == 0
    )
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary) == {"ransac-aerial"} and summary["ransac-aerial"]["queries"] == 2
    assert "replaces --modalities" in capsys.readouterr().err
    ids = set(DatasetReader(data).splits[split])
    import csv

    rows = list(csv.DictReader((out / "errors.csv").open()))
    assert len(rows) == 2 and {r["segment"] for r in rows} <= ids
    assert all(math.isfinite(float(r["err_m"])) for r in rows)
    # a map folder that is not one
    assert (
        snapseg_cli(
            "localize",
            data,
            run,
            tmp_path / "loc2",
            "--split",
            split,
            "--stitched",
            str(tmp_path),
            "--num-poses",
            "200",
        )
        == 2
    )


def test_localize_stitched_evaluates_only_the_segments_on_the_map(tmp_path):
    """A map of one of a split's two segments: only that segment's queries are localized (the others' tiles
    are not on it), and every query of the dataset is still checked."""
    from helpers.pretrain_scene import write_dataset
    from localize.config import LocalizeConfig
    from localize.run import localize
    from snapseg.model import MapperConfig, NeuralMapper

    data = write_dataset(tmp_path / "data", {"s0": "test", "s1": "test"}, queries_per_segment=2)
    run = tmp_path / "run"
    NeuralMapper.fresh(MapperConfig.preset("tiny"), 0).save(run)
    assert snapseg_cli("map", data, run, tmp_path / "map", "--segments", "s1", "--no-preview") == 0
    res = localize(
        data,
        run,
        tmp_path / "loc",
        LocalizeConfig(stitched=str(tmp_path / "map"), num_poses=100, coarse_to_fine=True, figures=0, chance_draws=0),
        progress=False,
    )
    assert {r.segment for r in res.records} == {"s1"} and len(res.records) == 2
    assert {r.modality for r in res.records} == {"multi"}
