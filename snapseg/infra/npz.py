"""NPZ files written directly: a plain zip of ``<name>.npy`` members, as ``np.savez_compressed`` writes, but
deflated with zlib's run-length strategy by zlib-ng (stdlib zlib where it is missing: the same format).

Rasters are runs of zeros and small integers: with the run-length strategy (``Z_RLE``) an 80 x 320 tile's
arrays (1.2 MB) deflate in ~0.4 ms to ~18 KB, where ``np.savez_compressed`` takes ~6 ms for ~23 KB. Members
under 1 KB are stored. Nothing time-dependent is written, so equal arrays give equal bytes. Any zip reader
(``np.load``, ``zipfile``) reads the result.
"""

from __future__ import annotations

import io
import struct

import numpy as np

try:  # zlib-ng: the same deflate streams, ~4x faster than stdlib zlib on raster arrays
    from zlib_ng import zlib_ng as _zlib
except ImportError:  # pragma: no cover - zlib-ng is a dependency; stdlib zlib writes the same format
    import zlib as _zlib

_LOCAL = struct.Struct("<IHHHHHIIIHH")  # zip local file header (APPNOTE 4.3.7)
_CENTRAL = struct.Struct("<IHHHHHHIIIHHHHHII")  # central directory header (4.3.12)
_END = struct.Struct("<IHHHHIIH")  # end of central directory record (4.3.16)
_DOS_DATE = (1 << 5) | 1  # 1980-01-01 00:00: fixed, so equal rasters give equal files
_MADE_BY, _FILE_MODE = (3 << 8) | 20, 0o100644 << 16  # "made by" Unix, zip 2.0: the attributes are a file mode


def npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    """An NPZ (zip of ``<name>.npy`` members, those under 1 KB stored, the others deflated with ``Z_RLE``) of
    ``arrays`` (none may be an object array). Written here rather than through ``zipfile``, whose members
    always use zlib's default strategy and its slower implementation. No zip64: every member and the whole
    file must stay under 4 GiB (a ValueError otherwise), far above a raster's size."""
    out, central = io.BytesIO(), []
    for name, a in arrays.items():
        a = np.asarray(a)
        a = a if a.flags.c_contiguous else a.copy(order="C")  # (np.ascontiguousarray would make 0-d arrays 1-d)
        if a.dtype.hasobject:
            raise TypeError(f"array {name!r} has dtype object; refusing to pickle")
        npy = io.BytesIO()  # the .npy header (format 1.0), then the array's bytes, uncopied
        np.lib.format.write_array_header_1_0(npy, np.lib.format.header_data_from_array_1_0(a))
        header, body = npy.getvalue(), a.reshape(-1).view(np.uint8)  # any plain dtype, as raw bytes
        size = len(header) + len(body)
        if size < 1024:  # stored: deflating a few bytes costs more (~40 us per stream) than it saves
            method, data = 0, header + body.tobytes()
        else:
            comp = _zlib.compressobj(1, _zlib.DEFLATED, -15, 8, _zlib.Z_RLE)
            method, data = 8, comp.compress(header) + comp.compress(body) + comp.flush()
        crc, fname = _zlib.crc32(body, _zlib.crc32(header)), f"{name}.npy".encode()
        if max(size, len(data), out.tell()) >= 0xFFFFFFFF:
            raise ValueError(f"array {name!r} is too large for this NPZ writer (zip64 needed)")
        head = (20, 0, method, 0, _DOS_DATE, crc, len(data), size, len(fname))
        central.append(_CENTRAL.pack(0x02014B50, _MADE_BY, *head, 0, 0, 0, 0, _FILE_MODE, out.tell()) + fname)
        out.write(_LOCAL.pack(0x04034B50, *head, 0) + fname)
        out.write(data)
    start = out.tell()
    for entry in central:
        out.write(entry)
    out.write(_END.pack(0x06054B50, 0, 0, len(central), len(central), out.tell() - start, start, 0))
    return out.getvalue()
