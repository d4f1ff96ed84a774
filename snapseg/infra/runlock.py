"""One process per output folder: an exclusive lock on ``.<name>.lock`` beside ``--out``.

The lock is an ``flock`` on that file, which holds the owner's pid, command and start time for the message
a second process gets. The kernel drops the lock when its owner dies (even by kill -9), so a lock file left
behind is stale by construction: the next process takes it over. DDP ranks other than the launching one
(their RANK / LOCAL_RANK / NODE_RANK are set and non-zero) share their launcher's lock and take none.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import socket
import sys
import time
from collections.abc import Iterator
from pathlib import Path

from .errors import OutputError

RANK_VARIABLES = ("RANK", "LOCAL_RANK", "NODE_RANK", "GROUP_RANK")


def lock_path(out: str | os.PathLike) -> Path:
    out = Path(out).absolute()
    return out.parent / f".{out.name}.lock"


def is_launching_rank() -> bool:
    return all(os.environ.get(v, "0") in ("", "0") for v in RANK_VARIABLES)


def _holder(path: Path) -> str:
    try:
        info = json.loads(path.read_text())
        since = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(info["since"]))
        return f"pid {info['pid']} on {info['host']}, `{info['command']}`, since {since}"
    except (OSError, ValueError, KeyError, TypeError):
        return "another process"


@contextlib.contextmanager
def locked(out: str | os.PathLike, command: str = "") -> Iterator[Path | None]:
    """Hold the lock of output folder ``out`` for the block; OutputError if another live process holds it.

    Yields the lock file (None on a non-launching DDP rank). The lock file is removed on release, and so
    are the parent folders made for it if the run left them empty (a refused run leaves no trace).
    """
    if not is_launching_rank():
        yield None
        return
    path = lock_path(out)
    made = [p for p in (path.parent, *path.parent.parents) if not p.exists()]  # removed again if left empty
    path.parent.mkdir(parents=True, exist_ok=True)
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise OutputError(
                out, f"is in use by {_holder(path)}; wait for it to finish or choose another --out"
            ) from None
        try:  # the file may have been unlinked by its previous owner between our open and our lock
            if os.fstat(fd).st_ino == os.stat(path).st_ino:
                break
        except FileNotFoundError:
            pass
        os.close(fd)
    try:
        info = {
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "since": time.time(),
            "command": command or " ".join(["snapseg", *sys.argv[1:]]),
        }
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(info).encode(), 0)
        yield path
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(path)
        os.close(fd)
        for p in made:  # deepest first; a folder the run filled stays
            with contextlib.suppress(OSError):
                p.rmdir()
