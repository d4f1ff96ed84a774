"""Neural mapper: frustum grid, column lifting vs a naive loop, rigid invariance, aerial resampling,
modality dropout, save/load."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from helpers.model_scene import aerial_for, look_pose, make_views, scene
from snapseg.geo.geometry import Pose3, rotation_z
from snapseg.geo.tiles import Tile
from snapseg.infra.errors import InputError
from snapseg.model import MapperConfig, NeuralMapper, load_mapper, query_grid
from snapseg.model.aerial import sample_north_up


def test_query_grid_is_snaps_frustum():
    q = query_grid(16.0, 72.0, 0.2)
    assert q.shape == (4652, 2)
    assert (q[:, 1] > 0).all() and (q[:, 1] < 16).all()
    assert (torch.atan2(q[:, 0], q[:, 1]).abs() < math.radians(36)).all()
    # every cell centre of the 0.2 m lattice in the FoV is present
    assert len({(round(x / 0.1), round(y / 0.1)) for x, y in q.tolist()}) == 4652


def _naive_columns(lifter, xy, z, feats, scores, cams, F_T_cam):
    """Per column, per plane, per view: project, pick the closest visible views, grid_sample each
    view alone, read the depth bins with np.interp in log-depth, pool, MLP, max over the column."""
    cfg = lifter.config
    v = feats.shape[0]
    bins = np.linspace(math.log(cfg.depth_min), math.log(cfg.depth_max), cfg.depth_bins)
    out, valid = [], []
    for x, y in xy.tolist():
        col = []
        for zk in z.tolist():
            p = torch.tensor([x, y, zk])
            cand = []
            for i in range(v):
                R, t = F_T_cam.R[i], F_T_cam.t[i]
                pc = R.T @ (p - t)
                uv, ok = cams[i].project(pc[None])
                if ok[0]:
                    cand.append((float((p - t).norm()), i, uv[0], float(pc[2])))
            cand.sort()
            cand = cand[: cfg.views_per_point]
            if not cand:
                continue
            fs, ss = [], []
            for _, i, uv, depth in cand:
                h, w = feats.shape[-2:]
                g = torch.stack([uv[0] / w * 2 - 1, uv[1] / h * 2 - 1]).reshape(1, 1, 1, 2)
                fv = F.grid_sample(feats[i : i + 1], g, align_corners=False, padding_mode="border").reshape(-1)
                sv = F.grid_sample(scores[i : i + 1], g, align_corners=False, padding_mode="border").reshape(-1)
                d = min(max(depth, cfg.depth_min), cfg.depth_max)
                ss.append(float(np.interp(math.log(d), bins, sv.numpy())))
                fs.append(fv)
            fs, ss = torch.stack(fs), torch.tensor(ss)
            wt = torch.softmax(ss, 0)
            mu = (wt[:, None] * fs).sum(0)
            var = (wt[:, None] * (fs - mu) ** 2).sum(0)
            col.append(lifter.mlp(torch.cat([mu, var, ss.max()[None]])))
        valid.append(bool(col))
        out.append(torch.stack(col).amax(0) if col else torch.zeros(cfg.feature_dim))
    return torch.stack(out), torch.tensor(valid)


def test_column_lifting_matches_naive_loop():
    torch.manual_seed(0)
    cfg = MapperConfig.preset("tiny", chunk_cells=7)  # several chunks, one partial
    mapper = NeuralMapper(cfg).eval()
    tile, views = scene()
    with torch.no_grad():
        feats, scores, cams = mapper.encode_views(views)
        tile3 = tile.world_T_tile(torch.float64).to_pose3()
        F_T_cam = (tile3.inverse() @ views.world_T_cam.to(torch.float64)).to(torch.float32)
        z = mapper._planes(F_T_cam.t[:, 2].median())
        xy = torch.as_tensor(tile.cell_centers("tile", dtype="float32")).reshape(-1, 2)[::5]
        got, got_valid = mapper.lifter(xy, z, feats, scores, cams, F_T_cam)
        ref, ref_valid = _naive_columns(mapper.lifter, xy, z, feats, scores, cams, F_T_cam)
    assert len(views) > cfg.views_per_point  # the closest-view selection is exercised
    assert got_valid.tolist() == ref_valid.tolist() and got_valid.any()
    torch.testing.assert_close(got, ref, atol=1e-5, rtol=1e-4)


def test_neural_map_is_invariant_to_a_rigid_motion_of_the_scene():
    torch.manual_seed(0)
    mapper = NeuralMapper(MapperConfig.preset("tiny", modalities=["streetview"])).eval()
    tile, views = scene()
    yaw, shift = 1.1, torch.tensor([30.0, -12.0, 3.0], dtype=torch.float64)
    M = Pose3(rotation_z(torch.tensor(yaw, dtype=torch.float64)), shift)
    c = M.transform(torch.tensor([[tile.cx, tile.cy, 0.0]], dtype=torch.float64))[0]
    tile2 = Tile(float(c[0]), float(c[1]), tile.yaw + yaw, tile.length, tile.width, tile.cell)
    views2 = make_views([(M @ Pose3.from_matrix(T)).matrix().numpy() for T in views.world_T_cam.matrix().double()])
    views2.images = views.images
    with torch.no_grad():
        a, b = mapper.build_map(tile, views, None), mapper.build_map(tile2, views2, None)
    assert a.valid.tolist() == b.valid.tolist() and a.valid.float().mean() > 0.5
    torch.testing.assert_close(a.features, b.features, atol=2e-4, rtol=1e-3)
    torch.testing.assert_close(a.matching, b.matching, atol=2e-4, rtol=1e-3)


def _bilinear_ref(img: np.ndarray, u: float, v: float) -> np.ndarray:
    h, w = img.shape[1:]
    x, y = min(max(u - 0.5, 0), w - 1), min(max(v - 0.5, 0), h - 1)
    x0, y0 = int(math.floor(x)), int(math.floor(y))
    x1, y1 = min(x0 + 1, w - 1), min(y0 + 1, h - 1)
    ax, ay = x - x0, y - y0
    return (1 - ay) * ((1 - ax) * img[:, y0, x0] + ax * img[:, y0, x1]) + ay * (
        (1 - ax) * img[:, y1, x0] + ax * img[:, y1, x1]
    )


def test_sample_north_up_matches_brute_force():
    g = torch.Generator().manual_seed(1)
    img = torch.rand(2, 9, 13, generator=g, dtype=torch.float64)
    origin, gsd = (100.0, 50.0), 0.3
    xy = torch.stack(
        [
            100 + torch.rand(40, generator=g, dtype=torch.float64) * 4.5,
            50 - torch.rand(40, generator=g, dtype=torch.float64) * 3.2,
        ],
        -1,
    )
    out, valid = sample_north_up(img, origin, gsd, xy)
    for n, (x, y) in enumerate(xy.tolist()):
        u, v = (x - origin[0]) / gsd, (origin[1] - y) / gsd
        assert bool(valid[n]) == (0 <= u < 13 and 0 <= v < 9)
        if valid[n]:
            np.testing.assert_allclose(out[:, n].numpy(), _bilinear_ref(img.numpy(), u, v), atol=1e-9)


def test_aerial_encoder_sees_the_orthophoto_at_the_mapper_cell_whatever_the_tile_cell():
    """Training maps may be coarser than the mapper's cell: the aerial CNN's input stays at config.cell."""
    seen = []

    class Spy(torch.nn.Module):
        def forward(self, x):
            seen.append(tuple(x.shape[-2:]))
            return x

    mapper = NeuralMapper(MapperConfig.preset("tiny", cell=0.25))
    mapper.aerial.encoder = Spy()
    for cell in (0.25, 0.5, 1.0):
        tile = Tile(10.0, 5.0, 0.0, length=8.0, width=4.0, cell=cell)
        feats, _ = mapper.aerial(tile, aerial_for(tile, gsd=0.25, seed=3))
        assert feats.shape[1:] == tile.shape
    # (8 + 2 * 4 margin) x (4 + 2 * 4) m at 0.25 m, every time
    assert seen == [(48, 64)] * 3


def test_aerial_branch_resamples_a_rotated_tile():
    mapper = NeuralMapper(MapperConfig.preset("tiny", cell=0.25))
    mapper.aerial.encoder = torch.nn.Identity()  # features = the north-up crop itself
    tile = Tile(10.0, 5.0, 0.7, length=8.0, width=4.0, cell=0.25)
    aerial = aerial_for(tile, gsd=0.25, seed=3)
    feats, valid = mapper.aerial(tile, aerial)
    assert valid.all() and feats.shape == (3, *tile.shape)
    img = aerial.image.numpy()
    centers = tile.cell_centers("world")
    for i in range(0, tile.shape[0], 3):
        for j in range(0, tile.shape[1], 5):
            x, y = centers[i, j]
            u, v = (x - aerial.origin[0]) / aerial.gsd, (aerial.origin[1] - y) / aerial.gsd
            np.testing.assert_allclose(feats[:, i, j].numpy(), _bilinear_ref(img, u, v), atol=1e-5)


def test_aerial_outside_the_orthophoto_is_invalid():
    mapper = NeuralMapper(MapperConfig.preset("tiny", modalities=["aerial"]))
    tile = Tile(10.0, 5.0, 0.0, length=8.0, width=4.0, cell=0.5)
    far = aerial_for(Tile(10.0, 17.0, 0.0, 8.0, 4.0, 0.5))  # covers y in [7, 27]: the tile (y in [3, 7]) misses it
    with torch.no_grad():
        nm = mapper.build_map(tile, None, far)
    assert not nm.valid.any() and (nm.features == 0).all() and (nm.matching == 0).all()


def test_modality_dropout_only_at_train_time():
    torch.manual_seed(0)
    mapper = NeuralMapper(MapperConfig.preset("tiny"))
    tile, views = scene()
    aerial = aerial_for(tile)
    with torch.no_grad():
        sv, sv_valid = mapper.streetview_plane(tile, views)
        ae, _ = mapper.aerial(tile, aerial)
        both = torch.where(sv_valid, torch.maximum(sv, ae), ae)
        for _ in range(4):
            torch.testing.assert_close(mapper.build_map(tile, views, aerial).features, both)
        seen = set()
        for _ in range(30):
            f = mapper.build_map(tile, views, aerial, train=True).features
            kind = [k for k, ref in (("both", both), ("sv", sv), ("aerial", ae)) if torch.allclose(f, ref)]
            assert kind, "a train-time map must be one of the fused combinations"
            seen.add(kind[0])
    assert seen == {"both", "sv", "aerial"}


class _Plane(torch.nn.Module):
    """A modality branch stub that returns a fixed (features, valid) plane."""

    def __init__(self, feats: torch.Tensor, valid: torch.Tensor):
        super().__init__()
        self.feats, self.valid = feats, valid

    def forward(self, tile, *_):
        return self.feats, self.valid


def _combination_counts(p: float, draws: int) -> dict[str, int]:
    """Train-time maps of a mapper with modality_dropout ``p`` whose two branches return fixed planes: street
    view 2.0 on the left half, aerial 1.0 everywhere. Each map is recognised by its validity and values."""
    torch.manual_seed(0)
    mapper = NeuralMapper(MapperConfig.preset("tiny", modality_dropout=p))
    c, rows, cols = mapper.config.feature_dim, 4, 6
    left = torch.zeros(rows, cols, dtype=torch.bool)
    left[:, :3] = True
    mapper.streetview_plane = _Plane(torch.full((c, rows, cols), 2.0), left).forward  # instance attribute
    mapper.aerial = _Plane(torch.full((c, rows, cols), 1.0), torch.ones(rows, cols, dtype=torch.bool))
    tile = Tile(10.0, 5.0, 0.0, length=3.0, width=2.0, cell=0.5)
    aerial = aerial_for(tile)
    counts = {"both": 0, "sv": 0, "aerial": 0}
    with torch.no_grad():
        for _ in range(draws):
            nm = mapper.build_map(tile, [None], aerial, train=True)
            if not nm.valid[:, 3:].any():
                assert nm.valid[:, :3].all() and (nm.features[:, :, :3] == 2).all()
                counts["sv"] += 1
            elif (nm.features[:, :, :3] == 1).all():
                assert nm.valid.all() and (nm.features == 1).all()
                counts["aerial"] += 1
            else:
                assert nm.valid.all() and (nm.features[:, :, :3] == 2).all() and (nm.features[:, :, 3:] == 1).all()
                counts["both"] += 1
    return counts


@pytest.mark.parametrize("p", [0.5, 0.3])
def test_modality_dropout_rates_pass_a_chi2_test(p):
    """Each modality is dropped with probability p, independently; if both are dropped both are kept:
    P(both) = (1-p)^2 + p^2, P(street view only) = P(aerial only) = p (1-p). 4000 seeded draws, chi^2 with
    2 degrees of freedom at the 0.1 % level (a wrong rate, e.g. 0.5 for 0.3, gives chi^2 > 200)."""
    from scipy.stats import chisquare

    n = 4000
    counts = _combination_counts(p, n)
    expected = {"both": (1 - p) ** 2 + p**2, "sv": p * (1 - p), "aerial": p * (1 - p)}
    obs = [counts[k] for k in expected]
    exp = [n * v for v in expected.values()]
    stat, pvalue = chisquare(obs, exp)
    assert stat == pytest.approx(sum((o - e) ** 2 / e for o, e in zip(obs, exp)))
    assert pvalue > 1e-3, (counts, stat)


def test_no_modality_dropout_at_rate_zero():
    assert _combination_counts(0.0, 500) == {"both": 500, "sv": 0, "aerial": 0}


def test_modality_dropout_never_leaves_a_map_without_valid_cells():
    """A tile no map view sees (street-view plane all invalid) but the orthophoto covers: a train-time map
    must still have valid cells; dropping the aerial plane leaves nothing to align to."""
    torch.manual_seed(0)
    mapper = NeuralMapper(MapperConfig.preset("tiny", modality_dropout=0.5))
    c, rows, cols = mapper.config.feature_dim, 4, 6
    mapper.streetview_plane = _Plane(torch.zeros(c, rows, cols), torch.zeros(rows, cols, dtype=torch.bool)).forward
    mapper.aerial = _Plane(torch.ones(c, rows, cols), torch.ones(rows, cols, dtype=torch.bool))
    tile = Tile(10.0, 5.0, 0.0, length=3.0, width=2.0, cell=0.5)
    aerial = aerial_for(tile)
    with torch.no_grad():
        empty = sum(not mapper.build_map(tile, [None], aerial, train=True).valid.any() for _ in range(100))
    assert empty == 0


def test_matching_features_are_unit_or_zero():
    mapper = NeuralMapper(MapperConfig.preset("tiny"))
    tile, views = scene()
    with torch.no_grad():
        q = mapper.build_query(make_views([views.world_T_cam.matrix()[0].numpy()]))
    n = q.matching.norm(dim=-1)
    assert q.valid.any()
    torch.testing.assert_close(n[q.valid], torch.ones_like(n[q.valid]), atol=1e-5, rtol=0)
    assert (n[~q.valid] == 0).all()


def test_save_load_round_trip(tmp_path):
    torch.manual_seed(0)
    mapper = NeuralMapper(MapperConfig.preset("tiny")).eval()
    tile, views = scene()
    aerial = aerial_for(tile)
    path = mapper.save(tmp_path / "run")
    assert path.name == "mapper.json" and (tmp_path / "run" / "mapper.safetensors").is_file()
    loaded = load_mapper(tmp_path / "run").eval()
    assert loaded.config == mapper.config
    qview = make_views([look_pose([10, 0, 1.5], 1.5)])
    with torch.no_grad():
        a, b = mapper.build_map(tile, views, aerial), loaded.build_map(tile, views, aerial)
        qa, qb = mapper.build_query(qview), NeuralMapper.load(path).build_query(qview)
    assert torch.equal(a.features, b.features) and torch.equal(a.matching, b.matching)
    assert torch.equal(qa.matching, qb.matching)


def test_load_errors_name_the_file(tmp_path):
    with pytest.raises(InputError, match="mapper.json"):
        NeuralMapper.load(tmp_path)
    NeuralMapper(MapperConfig.preset("tiny")).save(tmp_path)
    (tmp_path / "mapper.safetensors").write_bytes(b"junk")
    with pytest.raises(InputError, match="safetensors"):
        NeuralMapper.load(tmp_path)


def test_presets_round_trip_through_json():
    for name in ("tiny", "cpu", "paper"):
        cfg = MapperConfig.preset(name)
        assert MapperConfig.from_dict(cfg.to_dict()) == cfg
    paper = MapperConfig.preset("paper")
    assert (
        paper.backbone_blocks,
        paper.feature_dim,
        paper.matching_dim,
        paper.height_planes,
        paper.depth_bins,
        paper.views_per_point,
    ) == ([3, 4, 6, 3], 128, 32, 60, 32, 4)
    with pytest.raises(InputError):
        MapperConfig.from_dict({"bogus": 1})


def test_checkpointed_backbone_gives_the_same_gradients():
    from snapseg.model.backbones.resnet import ResNetV2

    torch.manual_seed(0)
    net = ResNetV2([1, 1], 8, checkpoint_units=True)
    x = torch.rand(1, 3, 32, 32)
    net(x)[-1].square().sum().backward()
    ref = [p.grad.clone() for p in net.parameters()]
    net.checkpoint_units = False
    net.zero_grad()
    net(x)[-1].square().sum().backward()
    for p, g in zip(net.parameters(), ref):
        torch.testing.assert_close(p.grad, g)


def test_view_chunked_encoder_gives_the_same_gradients():
    torch.manual_seed(0)
    mapper = NeuralMapper(MapperConfig.preset("tiny", encoder_chunk=1, checkpoint_backbones=True))
    tile, views = scene()
    mapper.build_map(tile, views, None).features.sum().backward()
    ref = {n: p.grad.clone() for n, p in mapper.named_parameters() if p.grad is not None}
    mapper.config.encoder_chunk = 0
    mapper.zero_grad()
    mapper.build_map(tile, views, None).features.sum().backward()
    got = {n: p.grad for n, p in mapper.named_parameters() if p.grad is not None}
    assert got.keys() == ref.keys() and ref
    for n in ref:
        torch.testing.assert_close(got[n], ref[n], atol=1e-4 * float(ref[n].abs().max()) + 1e-8, rtol=1e-4)


def test_a_dropped_aerial_plane_is_not_encoded():
    """The aerial branch runs in every train-time map but those that show the street-view plane alone (dropout
    removed the aerial plane and the street-view plane has valid cells), unless ``encode_dropped``."""
    torch.manual_seed(0)
    mapper = NeuralMapper(MapperConfig.preset("tiny", modality_dropout=0.5))
    c, rows, cols = mapper.config.feature_dim, 4, 6
    left = torch.zeros(rows, cols, dtype=torch.bool)
    left[:, :3] = True
    mapper.streetview_plane = _Plane(torch.full((c, rows, cols), 2.0), left).forward
    mapper.aerial = _Plane(torch.ones(c, rows, cols), torch.ones(rows, cols, dtype=torch.bool))
    calls = []
    mapper.aerial.register_forward_hook(lambda *_: calls.append(1))
    tile = Tile(10.0, 5.0, 0.0, length=3.0, width=2.0, cell=0.5)
    aerial = aerial_for(tile)
    with torch.no_grad():
        sv_only = 0
        for _ in range(200):
            nm = mapper.build_map(tile, [None], aerial, train=True)
            sv_only += not bool(nm.valid[:, 3:].any())
            assert ("aerial" in nm.planes) != (not nm.valid[:, 3:].any())
        assert 25 < sv_only < 80 and len(calls) == 200 - sv_only  # P(street view alone) = p (1 - p) = 0.25
        calls.clear()
        planes = [
            set(mapper.build_map(tile, [None], aerial, train=True, encode_dropped=True).planes) for _ in range(50)
        ]
    assert len(calls) == 50 and all(p == {"streetview", "aerial"} for p in planes)
