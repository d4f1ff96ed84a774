"""The outputs of an image encoder's frozen backbone prefix, computed once per image and kept in float16.

A frozen prefix (the first ``frozen_stages`` units of a backbone, their BatchNorm statistics fixed) maps the same
pixels to the same features at every step, in pretraining, localization and fine-tuning alike. The cache keeps
them per image:

- **key**: blake2b over the prefix's digest (backbone architecture, number of frozen units, and the names, dtypes,
  shapes and values of every parameter and buffer of those units) and the image the backbone is given (dtype,
  shape, bytes: the decoded pixels after resizing and padding, so a changed image file, resolution or image
  scale is another key, and so is an orthophoto crop at another place or cell size);
- **value**: the prefix's outputs for that image, float16 on the CPU: the stage outputs the decoder reads that the
  prefix produces, then (when units follow) the last frozen unit's output;
- **where**: a bounded in-memory LRU, and optionally a folder shared by any number of runs and processes:
  ``DIR/<key[:2]>/<key>.safetensors`` with tensors ``t0``, ``t1``, ... and metadata ``format``, ``key`` and
  ``sha256`` (of the tensors' bytes), each written atomically.

An entry is read only if its file parses, its key is the one asked for, and its bytes hash to its sha256: a
damaged or foreign entry is never used; it is recomputed and rewritten with one warning line. Fresh values are
rounded to float16 as well, so a result never depends on whether it came from the cache.
"""

from __future__ import annotations

import hashlib
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save_file
from torch import Tensor, nn

from snapseg.infra.atomic import atomic_path
from snapseg.infra.digests import module_digest
from snapseg.infra.progress import log

FORMAT = "snapseg.frozen-prefix"
DTYPE = torch.float16


def _tensor_bytes(t: Tensor) -> bytes:
    return t.detach().cpu().contiguous().reshape(-1).view(torch.uint8).numpy().tobytes()


def _payload_digest(tensors: list[Tensor]) -> str:
    h = hashlib.sha256()
    for t in tensors:
        h.update(f"{t.dtype}:{tuple(t.shape)}".encode())
        h.update(_tensor_bytes(t))
    return h.hexdigest()


@dataclass
class CacheStats:
    hits: int = 0
    misses: int = 0
    rebuilt: int = 0  # damaged folder entries recomputed


class FrozenPrefixCache:
    """Per-image prefix outputs: ``memory_bytes`` of float16 tensors in an LRU, and ``folder`` (None: memory
    only) on disk."""

    def __init__(self, folder: str | Path | None = None, memory_bytes: int = 4 << 30):
        self.folder = None if folder is None else Path(folder)
        self.memory_bytes = memory_bytes
        self._memory: OrderedDict[str, list[Tensor]] = OrderedDict()
        self._held = 0
        self.stats = CacheStats()

    @staticmethod
    def key(prefix_digest: str, image: Tensor) -> str:
        """The entry of one (3, H, W) image under a prefix of digest ``prefix_digest``."""
        h = hashlib.blake2b(digest_size=20)
        h.update(f"{prefix_digest}:{image.dtype}:{tuple(image.shape)}:".encode())
        h.update(_tensor_bytes(image))
        return h.hexdigest()

    def path(self, key: str) -> Path:
        assert self.folder is not None
        return self.folder / key[:2] / f"{key}.safetensors"

    def get(self, key: str) -> list[Tensor] | None:
        """The float16 tensors of ``key``, or None when absent (or damaged: then a warning says so)."""
        if key in self._memory:
            self._memory.move_to_end(key)
            self.stats.hits += 1
            return self._memory[key]
        tensors = self._read(key) if self.folder is not None else None
        if tensors is None:
            self.stats.misses += 1
            return None
        self.stats.hits += 1
        self._remember(key, tensors)
        return tensors

    def put(self, key: str, tensors: list[Tensor]) -> None:
        """Keep float16 CPU ``tensors`` under ``key`` (in memory, and written to the folder)."""
        self._remember(key, tensors)
        if self.folder is not None:
            meta = {"format": FORMAT, "key": key, "sha256": _payload_digest(tensors)}
            with atomic_path(self.path(key)) as tmp:
                save_file({f"t{i}": t.contiguous() for i, t in enumerate(tensors)}, str(tmp), metadata=meta)

    def _remember(self, key: str, tensors: list[Tensor]) -> None:
        size = sum(t.numel() * t.element_size() for t in tensors)
        if size > self.memory_bytes:
            return
        self._memory[key] = tensors
        self._held += size
        while self._held > self.memory_bytes:
            _, old = self._memory.popitem(last=False)
            self._held -= sum(t.numel() * t.element_size() for t in old)

    def _read(self, key: str) -> list[Tensor] | None:
        path = self.path(key)
        if not path.is_file():
            return None
        try:
            with safe_open(str(path), framework="pt") as f:
                meta = f.metadata() or {}
                tensors = [f.get_tensor(f"t{i}") for i in range(len(f.keys()))]
        except (SafetensorError, OSError, ValueError, RuntimeError) as e:
            problem = f"unreadable ({e})"
        else:
            if meta.get("format") != FORMAT or meta.get("key") != key:
                problem = "written for another key"
            elif meta.get("sha256") != _payload_digest(tensors) or any(t.dtype != DTYPE for t in tensors):
                problem = "its tensors do not match their checksum"
            else:
                return tensors
        log.warning(f"warning: {path}: damaged frozen-prefix cache entry, {problem}; recomputed")
        self.stats.rebuilt += 1
        return None


class PrefixRunner:
    """Runs the first ``units`` units of ``backbone`` (frozen: no gradient, fixed statistics) through a cache.

    ``backbone`` provides ``units`` (its freezable units), ``num_units`` and ``forward_units(x, start, stop,
    outs)`` (:mod:`snapseg.model.backbones`)."""

    def __init__(self, backbone: nn.Module, units: int, arch: str):
        self.backbone, self.units, self.arch = backbone, units, arch
        self._digest: tuple[tuple, str] | None = None

    def digest(self) -> str:
        """Digest of the prefix's architecture and weights, recomputed only when a tensor of it was replaced or
        changed in place (its storage or version counter moved)."""
        units = self.backbone.units[: self.units]
        tensors = [t for u in units for m in u.modules() for t in (*m._parameters.values(), *m._buffers.values())]
        stamp = tuple((t.data_ptr(), t._version) for t in tensors if t is not None)
        if self._digest is None or self._digest[0] != stamp:
            self._digest = (stamp, f"{self.arch}:{self.units}:{module_digest(nn.ModuleList(units))}")
        return self._digest[1]

    def __call__(self, images: Tensor, cache: FrozenPrefixCache) -> tuple[list[Tensor], Tensor]:
        """(B, 3, H, W) images -> (prefix stage outputs, the input of the next unit), as ``forward_units`` gives
        them for the prefix, each rounded through float16 and in ``images``' dtype and device."""
        whole = self.units >= self.backbone.num_units
        digest = self.digest()
        keys = [cache.key(digest, im) for im in images]
        found = [cache.get(k) for k in keys]
        missing = [i for i, f in enumerate(found) if f is None]
        if missing:
            with torch.no_grad():
                outs, x = self.backbone.forward_units(images[missing], 0, self.units)
            parts = outs if whole else [*outs, x]
            for j, i in enumerate(missing):
                found[i] = [p[j].to("cpu", DTYPE) for p in parts]
                cache.put(keys[i], found[i])
        stacked = [
            torch.stack([f[level] for f in found]).to(images.device, images.dtype) for level in range(len(found[0]))
        ]
        return (stacked, stacked[-1]) if whole else (stacked[:-1], stacked[-1])
