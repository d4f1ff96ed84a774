"""The settings of `snapseg export` (:class:`ExportConfig`, the CLI's flags)."""

from __future__ import annotations

import math
from dataclasses import dataclass

from snapseg.infra.errors import InputError


@dataclass(frozen=True)
class ExportConfig:
    crs: str | None = None  # CRS of a dataset that has none (EPSG:<code> or WKT, projected); needs --origin
    origin: tuple[float, ...] | None = None  # E,N[,H]: CRS coordinates of the dataset's local (0, 0, 0)
    model_similarity: tuple[float, ...] | None = None  # S,HEADING_DEG,TX,TY,TZ: COLMAP model frame from local

    def __post_init__(self):
        if self.origin is not None and (len(self.origin) not in (2, 3) or not all(map(math.isfinite, self.origin))):
            raise InputError("--origin", f"expected E,N or E,N,H (finite numbers), got {self.origin}")
        s = self.model_similarity
        if s is not None and (len(s) != 5 or not all(map(math.isfinite, s)) or not s[0] > 0):
            raise InputError("--model-similarity", f"expected S,HEADING_DEG,TX,TY,TZ with S > 0, got {s}")
