"""Real faults for the reliability tests: `snapseg` in a child process, killed with SIGKILL at a chosen
moment, or run under a file-size limit (a full disk without mounting one).

The child may be slowed down (a sleep after each call of named functions) so that a kill lands mid-run
rather than racing the end; the fault itself is never simulated.
"""

from __future__ import annotations

import json
import os
import resource
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

CHILD = r"""
import functools, importlib, json, sys, time
argv, slow = json.loads(sys.argv[1]), json.loads(sys.argv[2])
for module, qualname, delay in slow:
    owner = importlib.import_module(module)
    *path, name = qualname.split(".")
    for part in path:
        owner = getattr(owner, part)
    def slowed(f, delay=delay):
        @functools.wraps(f)
        def g(*a, **k):
            out = f(*a, **k)
            time.sleep(delay)
            return out
        return g
    setattr(owner, name, slowed(getattr(owner, name)))
from snapseg.app.cli import main
sys.exit(main(argv))
"""


def _env() -> dict:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), str(ROOT / "tests")]))
    env.setdefault("OMP_NUM_THREADS", "1")
    return env


def start(argv: list[str], slow: list[tuple[str, str, float]] = (), **popen) -> subprocess.Popen:
    """Start ``snapseg ARGV`` in a child; ``slow``: (module, qualified name, seconds) to sleep after each call."""
    return subprocess.Popen(
        [sys.executable, "-c", CHILD, json.dumps(argv), json.dumps([list(s) for s in slow])],
        cwd=ROOT,
        env=_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        **popen,
    )


def kill_when(
    argv: list[str], ready: Callable[[], bool], slow: list[tuple[str, str, float]] = (), timeout: float = 240.0
) -> None:
    """Run ``snapseg ARGV`` and SIGKILL it as soon as ``ready()`` holds; AssertionError if it ended first."""
    proc = start(argv, slow)
    t0 = time.monotonic()
    while not ready():
        if proc.poll() is not None:
            out, err = proc.communicate()
            raise AssertionError(f"the child ended (status {proc.returncode}) before the kill point:\n{err[-3000:]}")
        if time.monotonic() - t0 > timeout:
            proc.kill()
            raise AssertionError("the kill point was not reached in time")
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.communicate()
    assert proc.returncode == -signal.SIGKILL


def run_with_file_size_limit(argv: list[str], max_bytes: int, timeout: float = 240.0) -> subprocess.CompletedProcess:
    """Run ``snapseg ARGV`` where no file may grow past ``max_bytes`` (RLIMIT_FSIZE; SIGXFSZ ignored, so a
    write past it fails with EFBIG as on a full disk)."""

    def limit() -> None:
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (max_bytes, max_bytes))

    return subprocess.run(
        [sys.executable, "-c", CHILD, json.dumps(argv), "[]"],
        cwd=ROOT,
        env=_env(),
        capture_output=True,
        text=True,
        preexec_fn=limit,
        timeout=timeout,
    )
