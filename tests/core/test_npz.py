"""snapseg.infra.npz: the direct NPZ writer of the rasters, checked against numpy's own NPZ files and zipfile."""

from __future__ import annotations

import zipfile

import numpy as np
import pytest

from rasterize import RasterResult, bin_points
from rasterize.config import RasterConfig
from snapseg.geo.tiles import Tile
from snapseg.infra.npz import npz_bytes


def test_raster_save_holds_what_savez_compressed_holds(tmp_path):
    rng = np.random.default_rng(2)
    xyz = np.column_stack([rng.uniform(-5, 5, 500), rng.uniform(-3, 3, 500), rng.uniform(0, 3, 500)])
    r = bin_points(xyz, rng.integers(-1, 10, 500), Tile(0.0, 0.0, 0.2, 8.0, 4.0, 0.5, z_min=0.5), RasterConfig(1, 2))
    np.savez_compressed(tmp_path / "ref.npz", **r.arrays())
    r.save(tmp_path / "fast.npz")
    with np.load(tmp_path / "ref.npz") as a, np.load(tmp_path / "fast.npz") as b:
        assert a.files == b.files == ["surface", "objects", "counts", "observed", "surface_classes",
                                      "object_classes", "tile", "z_range", "min_points"]  # fmt: skip
        for name in a.files:
            assert a[name].dtype == b[name].dtype and a[name].tobytes() == b[name].tobytes(), name
    back = RasterResult.load(tmp_path / "fast.npz")
    for name in ("surface", "objects", "counts", "observed"):
        assert np.array_equal(getattr(back, name), getattr(r, name)), name
    assert (back.tile, back.params) == (r.tile, r.params)
    with zipfile.ZipFile(tmp_path / "fast.npz") as z:  # a valid zip: CRCs and sizes checked by zipfile itself
        assert z.testzip() is None
        for info in z.infolist():
            assert info.compress_type == (zipfile.ZIP_STORED if info.file_size < 1024 else zipfile.ZIP_DEFLATED)
    r.save(tmp_path / "again.npz")  # no timestamps inside: equal rasters give equal bytes
    assert (tmp_path / "again.npz").read_bytes() == (tmp_path / "fast.npz").read_bytes()


def test_npz_bytes_round_trips_any_plain_array(tmp_path):
    rng = np.random.default_rng(4)
    arrays = {
        "empty": np.zeros((0, 3), np.float32),
        "scalar": np.array(7, np.int16),
        "strided": rng.integers(0, 9, (40, 30), np.uint32)[::3, ::-2],  # not contiguous: written in C order
        "text": np.array(["road", "sidewalk"]),
        "big_endian": np.arange(5, dtype=">f8"),
        "flags": rng.random((50, 40)) < 0.1,  # 2 KB: deflated
        "times": np.array(["2026-12-17T09:00", "1970-01-01"], "datetime64[s]"),
        "records": np.array([(1, 2.5), (3, -1.0)], [("id", "<i4"), ("v", "<f8")]),
    }
    (tmp_path / "a.npz").write_bytes(npz_bytes(arrays))
    with np.load(tmp_path / "a.npz") as z:
        assert z.files == list(arrays)
        for name, a in arrays.items():
            assert z[name].dtype == a.dtype and z[name].shape == a.shape and np.array_equal(z[name], a), name
    with zipfile.ZipFile(tmp_path / "a.npz") as z:
        assert z.testzip() is None and z.getinfo("flags.npy").compress_type == zipfile.ZIP_DEFLATED
    with pytest.raises(TypeError, match="object"):
        npz_bytes({"o": np.array([{}], dtype=object)})
