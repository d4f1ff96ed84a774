"""The snapseg class taxonomy and the registry of class maps from source taxonomies.

Ten classes in a fixed order, everywhere: five surfaces (one per cell) then five objects (any number
per cell). Surface rasters use 255 for "no surface label". Source labels map to these ids through a
:class:`ClassMap`; unmapped source ids are *ignored* (-1): they still mark a cell observed.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from snapseg.infra.atomic import read_json
from snapseg.infra.errors import InputError

SURFACE_CLASSES: tuple[str, ...] = ("road", "sidewalk", "crosswalk", "building", "tree")
OBJECT_CLASSES: tuple[str, ...] = ("fence", "pole", "street_light", "traffic_sign", "traffic_light")
CLASSES: tuple[str, ...] = SURFACE_CLASSES + OBJECT_CLASSES
CLASS_IDS: dict[str, int] = {name: i for i, name in enumerate(CLASSES)}
NUM_SURFACE = len(SURFACE_CLASSES)
NUM_OBJECT = len(OBJECT_CLASSES)
NO_SURFACE = 255
IGNORED = -1

# Ids >= 10 used by the synthetic city for material outside the taxonomy (ignored by the
# `snapseg` class map). Documented in docs/format.md.
SYNTH_EXTRA_IDS: dict[int, str] = {
    10: "car",
    11: "terrain",
    12: "curb",
    13: "clutter",
    14: "other_structure",
}

# RGB colours for figures, one per class (and grey for "no label").
CLASS_COLORS: dict[str, tuple[int, int, int]] = {
    "road": (128, 64, 128),
    "sidewalk": (244, 35, 232),
    "crosswalk": (255, 255, 255),
    "building": (70, 70, 70),
    "tree": (107, 142, 35),
    "fence": (190, 153, 153),
    "pole": (153, 153, 153),
    "street_light": (250, 170, 30),
    "traffic_sign": (220, 220, 0),
    "traffic_light": (255, 0, 0),
}
NO_LABEL_COLOR = (0, 0, 0)


@dataclass(frozen=True)
class ClassMap:
    """Maps integer source ids to snapseg class ids (0-9); every other id maps to IGNORED (-1).

    ``mask``: bits applied to raw ids first (SemanticKITTI keeps ``label & 0xFFFF``).
    """

    name: str
    mapping: dict[int, int]
    mask: int | None = None
    description: str = ""
    _lut: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        for src, dst in self.mapping.items():
            if src < 0:
                raise ValueError(f"class map {self.name}: negative source id {src}")
            if not 0 <= dst < len(CLASSES):
                raise ValueError(f"class map {self.name}: target id {dst} is not a snapseg class")
        lut = np.full(max(self.mapping, default=-1) + 1, IGNORED, np.int16)
        for src, dst in self.mapping.items():
            lut[src] = dst
        object.__setattr__(self, "_lut", lut)

    def apply(self, labels: np.ndarray) -> np.ndarray:
        """Integer source labels (N,) -> snapseg ids (N,) int16, IGNORED where unmapped."""
        labels = np.asarray(labels)
        if not np.issubdtype(labels.dtype, np.integer):
            raise TypeError(f"labels must be integers, got dtype {labels.dtype}")
        ids = labels.astype(np.int64)
        if self.mask is not None:
            ids &= self.mask
        # one gather from the table padded with IGNORED on both sides: ids < 0 -> 0, ids >= len -> last
        n = len(self._lut)
        padded = np.concatenate([[IGNORED], self._lut, [IGNORED]]).astype(np.int16)
        np.clip(ids, -1, n, out=ids)
        ids += 1
        return padded[ids]

    @classmethod
    def from_names(cls, name: str, mapping: dict[int, str], **kw) -> ClassMap:
        return cls(name, {int(k): CLASS_IDS[v] for k, v in mapping.items()}, **kw)


_REGISTRY: dict[str, ClassMap] = {}


def register_class_map(cmap: ClassMap) -> ClassMap:
    _REGISTRY[cmap.name] = cmap
    return cmap


def class_map_names() -> list[str]:
    return sorted(_REGISTRY)


def load_class_map_json(path: str | Path) -> ClassMap:
    """Read ``{"name": ..., "map": {"<source id>": "<class>"}}`` (class names of the taxonomy)."""
    path = Path(path)
    if not path.exists():
        raise InputError(path, "cannot read class map: the file does not exist")
    doc = read_json(path)
    if not isinstance(doc, dict) or not isinstance(doc.get("map"), dict):
        raise InputError(path, 'class map must be an object with a "map" object')
    mapping: dict[int, int] = {}
    for src, cls_name in doc["map"].items():
        try:
            src_id = int(src)
        except ValueError:
            raise InputError(path, f"source id {src!r} is not an integer") from None
        if src_id < 0:
            raise InputError(path, f"source id {src_id} is negative")
        if not isinstance(cls_name, str) or cls_name not in CLASS_IDS:
            raise InputError(path, f"unknown class name {cls_name!r} for id {src}; known: {', '.join(CLASSES)}")
        mapping[src_id] = CLASS_IDS[cls_name]
    return ClassMap(str(doc.get("name", path.stem)), mapping)


def get_class_map(name_or_path: str | Path) -> ClassMap:
    """A registered class map by name, or a user JSON file by path."""
    key = str(name_or_path)
    if key in _REGISTRY:
        return _REGISTRY[key]
    if key.endswith(".json") or Path(key).is_file():
        return load_class_map_json(key)
    raise InputError(None, f"unknown class map {key!r}; known: {', '.join(class_map_names())} or a .json file")


register_class_map(
    ClassMap("snapseg", {i: i for i in range(len(CLASSES))}, description="snapseg ids 0-9; ids >= 10 ignored")
)
register_class_map(
    ClassMap.from_names(
        "semantickitti",
        {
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
        },
        mask=0xFFFF,
        description="SemanticKITTI raw ids (label & 0xFFFF)",
    )
)
register_class_map(
    ClassMap.from_names(
        "asprs", {6: "building", 4: "tree", 5: "tree", 11: "road"}, description="ASPRS LAS classification"
    )
)
