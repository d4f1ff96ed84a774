"""Readers of rasterize against the real files in ../shared/realdata, KITTI accumulation, class maps."""

import math
from pathlib import Path

import numpy as np
import pytest
from test_rasterize import brute_force

from rasterize import bin_points, read_points
from rasterize.sources import PointSource, load_sources
from snapseg.data.classes import CLASS_IDS, get_class_map
from snapseg.data.kitti_calib import read_calib, read_poses, world_T_scans
from snapseg.data.pointio import detect_format, read_semantickitti, write_labelled_ply, write_points_npz
from snapseg.geo.tiles import Tile
from snapseg.infra.errors import InputError

REAL = Path(__file__).resolve().parents[2].parent / "shared" / "realdata"
real = pytest.mark.skipif(not REAL.is_dir(), reason=f"real data folder {REAL} is absent (fresh clone)")
KITTI_BIN = REAL / "semantickitti" / "000000.bin"


def hits(ids: np.ndarray) -> set[str]:
    names = {v: k for k, v in CLASS_IDS.items()}
    return {names[i] for i in np.unique(ids) if i >= 0}


@real
def test_semantickitti_reader_and_class_map():
    xyz, labels = read_points(KITTI_BIN)
    assert xyz.shape == (123389, 3) and xyz.dtype == np.float64 and labels.dtype == np.uint32
    raw = np.fromfile(KITTI_BIN, np.float32).reshape(-1, 4)
    np.testing.assert_array_equal(xyz, raw[:, :3].astype(np.float64))
    ids = get_class_map("semantickitti").apply(labels)
    sem = labels & 0xFFFF
    assert hits(ids) >= {"road", "sidewalk", "building", "tree", "pole", "traffic_sign"}
    # independent check of the map on the real ids
    expect = {
        40: "road",
        44: "road",
        60: "road",
        48: "sidewalk",
        50: "building",
        70: "tree",
        71: "tree",
        51: "fence",
        80: "pole",
        81: "traffic_sign",
    }
    for raw_id in np.unique(sem):
        got = set(np.unique(ids[sem == raw_id]).tolist())
        assert got == {CLASS_IDS[expect[raw_id]] if raw_id in expect else -1}, raw_id
    assert np.count_nonzero(ids == CLASS_IDS["road"]) == np.isin(sem, [40, 44, 60]).sum()


@real
def test_semantickitti_raster_matches_brute_force():
    xyz, labels = read_points(KITTI_BIN)
    ids = get_class_map("semantickitti").apply(labels)
    tile = Tile(3.0, -1.0, math.radians(20), 64.0, 16.0, 0.2, z_min=-3.0, z_max=1.0)
    r = bin_points(xyz, ids, tile)
    counts, surface, objects, observed = brute_force(xyz, ids, tile, 1, 2)
    np.testing.assert_array_equal(r.counts, counts)
    np.testing.assert_array_equal(r.surface, surface)
    np.testing.assert_array_equal(r.objects, objects)
    np.testing.assert_array_equal(r.observed, observed)
    assert r.surface[r.surface != 255].size > 1000 and r.objects[..., 1].any()  # road etc. and poles


@real
@pytest.mark.parametrize(
    "name,n",
    [
        ("sample_c.las", 14408),
        ("autzen_trim.las", 110000),
        ("ign_lidarhd_subset.las", 70840),
        ("ahn3_delft_1.laz", 640510),
    ],
)
def test_las_readers(name, n):
    import laspy

    path = REAL / "las" / name
    xyz, labels = read_points(path)
    assert xyz.shape == (n, 3) and labels.shape == (n,)
    las = laspy.read(path)
    np.testing.assert_allclose(xyz[:, 0], las.X * las.header.scales[0] + las.header.offsets[0], rtol=0, atol=1e-9)
    np.testing.assert_allclose(xyz[:, 2], las.Z * las.header.scales[2] + las.header.offsets[2], rtol=0, atol=1e-9)
    np.testing.assert_array_equal(labels, np.asarray(las.classification))
    assert detect_format(path) == path.suffix[1:]


@real
def test_asprs_map_on_real_las():
    xyz, labels = read_points(REAL / "las" / "sample_c.las")
    ids = get_class_map("asprs").apply(labels)
    assert np.array_equal(ids == CLASS_IDS["building"], labels == 6) and (labels == 6).sum() == 12525
    assert np.array_equal(ids == CLASS_IDS["tree"], np.isin(labels, [4, 5]))
    assert np.array_equal(ids == CLASS_IDS["road"], labels == 11)
    assert np.array_equal(ids == -1, np.isin(labels, [2, 3, 14, 31]))
    # a tile over the middle of the file, brute-force checked to the cell
    c = (xyz.min(0) + xyz.max(0)) / 2
    tile = Tile(c[0], c[1], 0.4, 64.0, 16.0, 0.5)
    r = bin_points(xyz, ids, tile)
    counts, surface, objects, observed = brute_force(xyz, ids, tile, 1, 2)
    np.testing.assert_array_equal(r.counts, counts)
    np.testing.assert_array_equal(r.surface, surface)
    np.testing.assert_array_equal(r.observed, observed)
    assert (r.surface == CLASS_IDS["building"]).sum() > 100

    xyz, labels = read_points(REAL / "las" / "ahn3_delft_1.laz")
    ids = get_class_map("asprs").apply(labels)
    assert hits(ids) == {"building"} and (ids == CLASS_IDS["building"]).sum() == 246753


# --- LAS / LAZ written here with laspy (a fresh clone has no ../shared real data) ------------------
LAS_SCALES, LAS_OFFSETS = np.array([0.01, 0.01, 0.001]), np.array([674000.0, 1206000.0, 10.0])


@pytest.fixture(scope="module")
def las_files(tmp_path_factory):
    """The same 2000 points as LAS (point format 3) and LAZ (format 6, lazrs): integer coordinates X, Y, Z,
    ASPRS classes drawn from {1, 2, 5, 6, 9, 11, 17}. Returns (folder, X (N, 3) int, classes (N,))."""
    import laspy

    root = tmp_path_factory.mktemp("las")
    rng = np.random.default_rng(4)
    n = 2000
    X = np.stack([rng.integers(-50_000, 50_000, n), rng.integers(-20_000, 20_000, n), rng.integers(0, 30_000, n)], 1)
    cls = rng.choice(np.array([1, 2, 5, 6, 9, 11, 17], np.uint8), n)
    for name, fmt, compressor in (("a.las", 3, laspy.LazBackend.Lazrs), ("a.laz", 6, laspy.LazBackend.Lazrs)):
        header = laspy.LasHeader(point_format=fmt, version="1.4" if fmt >= 6 else "1.2")
        header.scales, header.offsets = LAS_SCALES, LAS_OFFSETS
        las = laspy.LasData(header)
        las.X, las.Y, las.Z = X[:, 0], X[:, 1], X[:, 2]
        las.classification = cls
        las.write(str(root / name), laz_backend=compressor if name.endswith(".laz") else None)
    return root, X, cls


@pytest.mark.parametrize("name", ["a.las", "a.laz"])
def test_las_and_laz_files_written_by_laspy(las_files, name):
    root, X, cls = las_files
    path = root / name
    raw = path.read_bytes()
    # LAS header: "LASF", point data format id at byte 104; LAZ sets its compression bit (0x80)
    assert raw[:4] == b"LASF" and bool(raw[104] & 0x80) == (name == "a.laz")
    xyz, labels = read_points(path)
    assert detect_format(path) == name[-3:]
    assert xyz.dtype == np.float64 and xyz.shape == (len(X), 3)
    np.testing.assert_allclose(xyz, X * LAS_SCALES + LAS_OFFSETS, rtol=0, atol=1e-6)
    np.testing.assert_array_equal(labels, cls)
    ids = get_class_map("asprs").apply(labels)
    assert np.array_equal(ids == CLASS_IDS["building"], cls == 6) and np.array_equal(
        ids == CLASS_IDS["road"], cls == 11
    )
    assert np.array_equal(ids == CLASS_IDS["tree"], cls == 5) and np.array_equal(ids == -1, np.isin(cls, [1, 2, 9, 17]))


def test_truncated_laz_names_the_file(las_files, tmp_path):
    root, _, _ = las_files
    bad = tmp_path / "cut.laz"
    bad.write_bytes((root / "a.laz").read_bytes()[:400])
    with pytest.raises(InputError, match="not a readable LAS/LAZ file") as e:
        read_points(bad)
    assert "cut.laz" in str(e.value)


def test_ply_pcd_npz_readers(tmp_path):
    import open3d as o3d

    rng = np.random.default_rng(0)
    xyz, labels = rng.normal(size=(50, 3)), rng.integers(0, 20, 50)
    write_labelled_ply(tmp_path / "a.ply", xyz, labels, attribute="semantic")
    write_points_npz(tmp_path / "a.npz", xyz, labels)
    pcd = o3d.t.io.read_point_cloud(str(tmp_path / "a.ply"))
    o3d.t.io.write_point_cloud(str(tmp_path / "a.pcd"), pcd)
    for name, attr in (("a.ply", "semantic"), ("a.pcd", "semantic"), ("a.npz", "labels")):
        got_xyz, got_labels = read_points(tmp_path / name, label_attribute=attr)
        np.testing.assert_allclose(got_xyz, xyz, rtol=0, atol=0)
        np.testing.assert_array_equal(got_labels, labels)
    with pytest.raises(InputError, match="no label attribute 'labels'"):
        read_points(tmp_path / "a.ply")


def test_semantickitti_label_in_kitti_layout(tmp_path):
    (tmp_path / "velodyne").mkdir()
    (tmp_path / "labels").mkdir()
    np.arange(8, dtype=np.float32).reshape(2, 4).tofile(tmp_path / "velodyne" / "000007.bin")
    np.array([40 | (3 << 16), 81], np.uint32).tofile(tmp_path / "labels" / "000007.label")
    xyz, labels = read_semantickitti(tmp_path / "velodyne" / "000007.bin")
    assert xyz.tolist() == [[0, 1, 2], [4, 5, 6]]
    assert get_class_map("semantickitti").apply(labels).tolist() == [CLASS_IDS["road"], CLASS_IDS["traffic_sign"]]


def test_kitti_poses_accumulate_in_velodyne_frame(tmp_path):
    R = np.array([[0.0, -1, 0], [0, 0, -1], [1, 0, 0]])  # cam0_R_velo of KITTI (velo x forward = cam z)
    tr = np.eye(4)
    tr[:3, :3], tr[:3, 3] = R, [0.0, -0.08, -0.27]
    (tmp_path / "calib.txt").write_text(
        "P0: " + " ".join(["0"] * 12) + "\nTr: " + " ".join(map(str, tr[:3].ravel())) + "\n"
    )
    yaw = math.radians(90)  # second scan: 10 m forward, turned left by 90 degrees (about cam -y = up)
    pose1 = np.eye(4)
    pose1[:3, :3] = [[math.cos(yaw), 0, -math.sin(yaw)], [0, 1, 0], [math.sin(yaw), 0, math.cos(yaw)]]
    pose1[:3, 3] = [0, 0, 10]
    (tmp_path / "poses.txt").write_text("\n".join(" ".join(map(str, p[:3].ravel())) for p in (np.eye(4), pose1)) + "\n")
    pts = np.array([[1.0, 0, 0, 0], [0, 2, 0.5, 0]], np.float32)
    for i in range(2):
        pts.tofile(tmp_path / f"00000{i}.bin")
        np.array([40, 50], np.uint32).tofile(tmp_path / f"00000{i}.label")
    poses = world_T_scans(read_poses(tmp_path / "poses.txt"), read_calib(tmp_path / "calib.txt"))
    cmap = get_class_map("semantickitti")
    got = load_sources([PointSource(tmp_path / f"00000{i}.bin", cmap) for i in range(2)], poses)
    # camera 1 is 10 m ahead of camera 0, i.e. at velo0 x = 10 + 0.27 (the velodyne sits 0.27 m behind
    # the camera); turned left, its velodyne is 0.27 m behind it along world -y, forward = world +y,
    # left = world -x
    expect = np.array([[1, 0, 0], [0, 2, 0.5], [10.27, -0.27 + 1, 0], [10.27 - 2, -0.27, 0.5]])
    np.testing.assert_allclose(got.xyz, expect, atol=1e-9)
    assert got.ids.tolist() == [0, 3, 0, 3]
    with pytest.raises(InputError, match="has no pose"):
        pts.tofile(tmp_path / "000005.bin")
        np.array([40, 50], np.uint32).tofile(tmp_path / "000005.label")
        load_sources([PointSource(tmp_path / "000005.bin", cmap)], poses)
