"""The class taxonomy, the registered class maps and user JSON class maps."""

from __future__ import annotations

import json

import numpy as np
import pytest

from snapseg.data.classes import (
    CLASS_COLORS,
    CLASS_IDS,
    CLASSES,
    IGNORED,
    NO_SURFACE,
    NUM_OBJECT,
    NUM_SURFACE,
    OBJECT_CLASSES,
    SURFACE_CLASSES,
    SYNTH_EXTRA_IDS,
    ClassMap,
    class_map_names,
    get_class_map,
    load_class_map_json,
)
from snapseg.infra.errors import InputError


def test_class_order_and_ids():
    assert SURFACE_CLASSES == ("road", "sidewalk", "crosswalk", "building", "tree")
    assert OBJECT_CLASSES == ("fence", "pole", "street_light", "traffic_sign", "traffic_light")
    assert CLASSES == SURFACE_CLASSES + OBJECT_CLASSES
    assert CLASS_IDS == {
        "road": 0,
        "sidewalk": 1,
        "crosswalk": 2,
        "building": 3,
        "tree": 4,
        "fence": 5,
        "pole": 6,
        "street_light": 7,
        "traffic_sign": 8,
        "traffic_light": 9,
    }
    assert (NUM_SURFACE, NUM_OBJECT, NO_SURFACE, IGNORED) == (5, 5, 255, -1)
    assert set(CLASS_COLORS) == set(CLASSES)
    assert all(len(c) == 3 and all(0 <= v <= 255 for v in c) for c in CLASS_COLORS.values())


def test_synthetic_extra_ids_lie_outside_the_taxonomy():
    assert min(SYNTH_EXTRA_IDS) >= len(CLASSES)
    assert not set(SYNTH_EXTRA_IDS.values()) & set(CLASSES)


def test_registered_maps():
    assert {"snapseg", "semantickitti", "asprs"} <= set(class_map_names())


def test_snapseg_map_keeps_ids_0_to_9_and_ignores_the_rest():
    out = get_class_map("snapseg").apply(np.array([0, 4, 5, 9, 10, 14, 255, -3]))
    assert out.dtype == np.int16
    assert out.tolist() == [0, 4, 5, 9, -1, -1, -1, -1]


def test_semantickitti_map_masks_instance_bits():
    kitti = get_class_map("semantickitti")
    raw = np.array([40, 44, 60, 48, 50, 70, 71, 51, 80, 81, 10, 0, 99], np.uint32)
    expected = [0, 0, 0, 1, 3, 4, 4, 5, 6, 8, -1, -1, -1]
    assert kitti.apply(raw).tolist() == expected
    with_instances = raw | (np.arange(len(raw), dtype=np.uint32) + 7) << 16  # instance id in the upper 16 bits
    assert kitti.apply(with_instances).tolist() == expected
    assert kitti.apply(np.array([(123 << 16) | 50], np.int64)).tolist() == [CLASS_IDS["building"]]


def test_asprs_map():
    asprs = get_class_map("asprs")
    # 2 ground, 3 low vegetation, 4/5 medium/high vegetation, 6 building, 11 road surface
    assert asprs.apply(np.array([2, 3, 4, 5, 6, 11, 1], np.uint8)).tolist() == [-1, -1, 4, 4, 3, 0, -1]


def test_class_map_rejects_bad_definitions_and_labels():
    with pytest.raises(ValueError, match="not a snapseg class"):
        ClassMap("bad", {1: 10})
    with pytest.raises(ValueError, match="negative"):
        ClassMap("bad", {-1: 0})
    with pytest.raises(TypeError, match="integers"):
        get_class_map("snapseg").apply(np.array([0.5, 1.0]))
    assert ClassMap("empty", {}).apply(np.array([0, 1])).tolist() == [-1, -1]


def test_user_json_class_map(tmp_path):
    path = tmp_path / "mine.json"
    path.write_text(json.dumps({"name": "mine", "map": {"7": "road", "12": "traffic_light", "3": "tree"}}))
    cmap = get_class_map(path)
    assert cmap.name == "mine"
    assert cmap.apply(np.array([7, 12, 3, 4])).tolist() == [0, 9, 4, -1]
    nameless = tmp_path / "nameless.json"
    nameless.write_text(json.dumps({"map": {"1": "pole"}}))
    assert load_class_map_json(nameless).name == "nameless"


@pytest.mark.parametrize(
    "content, problem",
    [
        ('{"map": {"1": "lamp"}}', "unknown class name 'lamp'"),
        ('{"map": {"1": ["road"]}}', "unknown class name"),
        ('{"map": {"one": "road"}}', "source id 'one' is not an integer"),
        ('{"map": {"-2": "road"}}', "source id -2 is negative"),
        ('{"map": ["road"]}', '"map" object'),
        ('["road"]', '"map" object'),
        ('{"map": {"1": "road",}}', "not valid JSON"),
        ("", "not valid JSON"),
    ],
)
def test_bad_json_class_maps_name_the_file(tmp_path, content, problem):
    path = tmp_path / "bad.json"
    path.write_text(content)
    with pytest.raises(InputError) as e:
        get_class_map(str(path))
    assert str(e.value).startswith(f"{path}: ")
    assert problem in str(e.value)
    assert "\n" not in str(e.value)


def test_missing_or_unknown_class_maps(tmp_path):
    with pytest.raises(InputError, match="cannot read"):
        get_class_map(tmp_path / "absent.json")
    with pytest.raises(InputError, match="unknown class map 'cityscapes'.*semantickitti"):
        get_class_map("cityscapes")
