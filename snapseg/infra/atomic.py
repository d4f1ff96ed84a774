"""Atomic, durable file output: write a temporary sibling, fsync it, rename it onto the target, fsync the
folder. A crash (kill -9, power loss) leaves either the old file or the new one, never half a file.

Temporary names are ``.<stem>.<8 hex>.tmp<suffix>``; :func:`remove_temporaries` clears the ones a killed
process left (the CLI does it for a stage's output folder once it holds the folder's lock). Write failures
of the disk (full, file-size limit, read-only) become a one-line :class:`snapseg.infra.errors.OutputError` naming
the target. Nothing here touches the process umask: temporary files and folders are created with the usual
0o666 / 0o777 modes, which the kernel masks.
"""

from __future__ import annotations

import contextlib
import errno
import io
import json
import os
import re
import secrets
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from .errors import InputError, OutputError

# write failures that are the disk's, not the program's: reported as OutputError naming the target
DISK_ERRNOS = {errno.ENOSPC, errno.EFBIG, errno.EDQUOT, errno.EROFS, errno.EACCES}


def _tmp_name(path: Path) -> Path:
    return path.parent / f".{path.stem}.{secrets.token_hex(4)}.tmp{path.suffix}"


def _fsync(path: str | os.PathLike) -> None:
    """Make a file's data, or a folder's new entries and renames, durable."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextlib.contextmanager
def disk_errors(target: str | os.PathLike) -> Iterator[None]:
    """Turn a disk's write failure (see DISK_ERRNOS) into an OutputError naming ``target``."""
    try:
        yield
    except OSError as e:
        if e.errno in DISK_ERRNOS:
            raise OutputError(target, f"could not be written: {os.strerror(e.errno)}") from None
        raise


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success fsync it and rename it onto ``path``, on error
    delete it (the previous ``path``, if any, stays as it was).

    The temporary name keeps the suffix of ``path`` so that libraries which dispatch on it
    (open3d, cv2, np.savez) write the right format.
    """
    path = Path(path)
    with disk_errors(path):
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = _tmp_name(path)
        os.close(os.open(tmp, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o666))
        try:
            yield tmp
            _fsync(tmp)
            os.replace(tmp, path)
            _fsync(path.parent)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise


@contextlib.contextmanager
def atomic_dir(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary folder beside ``path``; on success its files are fsynced and it replaces ``path``
    as a whole (the old folder is renamed aside first and deleted only once the new one is in place)."""
    path = Path(path)
    with disk_errors(path):
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = _tmp_name(path)
        os.mkdir(tmp, 0o777)
        try:
            yield tmp
            for root, _, files in os.walk(tmp):
                for name in files:
                    _fsync(Path(root) / name)
                _fsync(root)
            old = None
            if path.exists():
                old = path.parent / f".{path.name}.{secrets.token_hex(4)}.old.tmp"
                os.replace(path, old)
            os.replace(tmp, path)
            _fsync(path.parent)
            if old is not None:
                shutil.rmtree(old)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise


_TEMPORARY = re.compile(r"^\..+\.[0-9a-f]{8}(\.old)?\.tmp(\.\w+)?$")


def remove_temporaries(folder: str | os.PathLike) -> int:
    """Delete the temporary files and folders that killed writers left in and beside ``folder`` (its own
    temporary copies), at any depth; returns how many. Call it only while no other process writes there
    (under the folder's :mod:`snapseg.infra.runlock`)."""
    folder = Path(folder)
    found = [p for p in folder.parent.glob(f".{folder.stem}.*") if _TEMPORARY.match(p.name)]
    if folder.is_dir():
        for root, dirs, files in os.walk(folder):
            found += [Path(root) / n for n in dirs + files if _TEMPORARY.match(n)]
            dirs[:] = [d for d in dirs if not _TEMPORARY.match(d)]
    for p in found:
        shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)
    return len(found)


def write_bytes(path: str | os.PathLike, data: bytes) -> None:
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:  # a disk error here becomes atomic_path's OutputError
            f.write(data)


def write_text(path: str | os.PathLike, text: str) -> None:
    write_bytes(path, text.encode("utf-8"))


def write_json(path: str | os.PathLike, obj: Any) -> None:
    """Write ``obj`` as indented, key-sorted JSON (deterministic bytes)."""
    write_text(path, json.dumps(obj, indent=2, sort_keys=True) + "\n")


def read_json(path: str | os.PathLike) -> Any:
    """The JSON document in ``path``; an InputError naming the file and, in one line, what is wrong with it
    (it does not exist, it cannot be read, or it is not valid JSON)."""
    path = Path(path)
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(path, "file does not exist") from None
    except OSError as e:
        raise InputError(path, f"cannot read: {e.strerror or e}") from None
    except UnicodeDecodeError as e:
        raise InputError(path, f"cannot read: {e}") from None
    except json.JSONDecodeError as e:
        raise InputError(path, f"not valid JSON: {e.msg} at line {e.lineno} column {e.colno}") from None


def write_jsonl(path: str | os.PathLike, records: list[dict]) -> None:
    write_text(path, "".join(json.dumps(r, sort_keys=True) + "\n" for r in records))


def save_npz(path: str | os.PathLike, compressed: bool = True, **arrays: np.ndarray) -> None:
    """Save arrays to ``path`` atomically (no object arrays: loadable with allow_pickle=False)."""
    for name, a in arrays.items():
        if np.asarray(a).dtype == object:
            raise TypeError(f"array {name!r} has dtype object; refusing to pickle")
    buf = io.BytesIO()
    (np.savez_compressed if compressed else np.savez)(buf, **arrays)
    write_bytes(path, buf.getvalue())
