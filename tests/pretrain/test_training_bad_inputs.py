"""Bad input to the training stages: every fault of the matrix below ends `snapseg pretrain` and
`snapseg finetune` with ONE line on stderr that names the file and the problem, exit status 2, no traceback
and no partial outputs, with and without DataLoader workers.

Faults: a missing image, a truncated image (PNG, and the same orthophoto as a JPEG), NaN in a pose, a
non-orthonormal rotation, an empty train split, a tile with no views (and no aerial image), a zero-byte
mapper.safetensors (pretrain: a zero-byte checkpoints/last.ckpt of a run folder that is resumed), and a run
folder / checkpoint of another config. Some are caught when the reader opens the dataset; the image faults
and the tile without inputs only when a tile is loaded, i.e. in a DataLoader worker with ``--workers 2``
(pretrain always; finetune in ``--from-scratch``, whose DataLoader reads the images; its frozen modes read
them in the main process while caching the maps).

Each broken dataset is a copy of one small base dataset (the tiny synthetic city, rasterized, with a
saved tiny mapper) with one thing broken; `snapseg.app.cli.main` runs in-process. stderr is captured at the
file-descriptor level (capfd), so lines that a C library (libpng, libjpeg) or a worker process writes
count too.
"""

from __future__ import annotations

import json
import re
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

# Lightning binds its log handler to the sys.stderr of its first import: imported here, at collection, that is
# pytest's session capture, not a capfd stream a later test has closed. Its start-up lines ("GPU available: ...",
# which a real CLI run prints on stderr too) are therefore not seen by capfd below.
import lightning  # noqa: F401
import pytest
import torch

from snapseg.app.cli import main
from snapseg.infra.errors import InputError, SnapsegError

TRAIN_SEG = "s0000"  # the synthetic city's train segment (val: s0001, test: s0002)
SEG_JSON = f"segments/{TRAIN_SEG}/segment.json"

PRETRAIN = ["--preset", "tiny", "--max-steps", "2", "--val-every", "100"]
FINETUNE = ["--max-steps", "2", "--val-every", "2", "--batch-size", "1", "--hidden", "8", "--quiet"]


# --------------------------------------------------------------------------------------------
# the base dataset, mapper and pretraining run (built once) and the case folder (a copy)
# --------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def base(tmp_path_factory) -> Path:
    """BASE/data: the tiny synthetic city (3 segments: train, val, test; 2 tiles each) with its rasters;
    BASE/mapper: a saved tiny mapper (mapper.json + mapper.safetensors)."""
    from rasterize.dataset_mode import rasterize_dataset
    from snapseg.model import MapperConfig, NeuralMapper
    from snapseg.synth import generate

    root = tmp_path_factory.mktemp("bad-inputs")
    rasterize_dataset(generate(root / "data", preset="tiny", segments=3, seed=0), progress=False)
    torch.manual_seed(0)
    NeuralMapper(MapperConfig.preset("tiny")).save(root / "mapper")
    return root


@pytest.fixture(scope="module")
def pretrain_run(base, tmp_path_factory) -> Path:
    """A finished 1-step pretraining run folder on the base data (resumed by the run-folder faults)."""
    run = tmp_path_factory.mktemp("pt-run") / "run"
    assert main(["pretrain", "--data", str(base / "data"), "--out", str(run), *PRETRAIN[:3], "1", *PRETRAIN[4:]]) == 0
    assert (run / "checkpoints" / "last.ckpt").is_file() and (run / "mapper.json").is_file()
    return run


@dataclass
class Case:
    """The folders of one case: a copy of the base data and mapper, ``run`` (a copy of the pretraining run
    for the run-folder faults, else a fresh path) and ``out`` (the finetune output)."""

    data: Path
    mapper: Path
    run: Path
    out: Path


def _segment(case: Case) -> dict:
    return json.loads((case.data / SEG_JSON).read_text())


def _write_segment(case: Case, seg: dict) -> None:
    (case.data / SEG_JSON).write_text(json.dumps(seg, indent=2))  # NaN is written as the literal NaN


def _truncate(path: Path) -> None:
    b = path.read_bytes()
    path.write_bytes(b[: len(b) // 2])


# --------------------------------------------------------------------------------------------
# the faults: each breaks one thing and says which file the message must name and a problem word
# --------------------------------------------------------------------------------------------
@dataclass
class Fault:
    apply: Callable[[Case], None]
    file: Callable[[Case], str]  # text the one line must contain: the offending file's path or name
    problem: str  # regex of the problem's wording


def _missing_image(case: Case) -> None:
    (case.data / _segment(case)["views"][0]["image"]).unlink()


def _aerial_png(case: Case) -> str:
    return _segment(case)["aerial"][0]["image"]


def _truncated_png(case: Case) -> None:
    _truncate(case.data / _aerial_png(case))


def _truncated_jpeg(case: Case) -> None:
    import cv2

    seg = _segment(case)
    png = case.data / seg["aerial"][0]["image"]
    jpg = png.with_suffix(".jpg")
    assert cv2.imwrite(str(jpg), cv2.imread(str(png)))
    _truncate(jpg)
    seg["aerial"][0]["image"] = jpg.relative_to(case.data).as_posix()
    _write_segment(case, seg)


def _nan_pose(case: Case) -> None:
    seg = _segment(case)
    seg["views"][1]["world_T_cam"][0][3] = float("nan")
    _write_segment(case, seg)


def _bad_rotation(case: Case) -> None:
    seg = _segment(case)
    seg["views"][1]["world_T_cam"][0][0] *= 1.5
    _write_segment(case, seg)


def _empty_split(case: Case) -> None:
    path = case.data / "dataset.json"
    meta = json.loads(path.read_text())
    meta["splits"]["train"] = []
    path.write_text(json.dumps(meta))
    _no_queries(case)  # its queries would name a segment of no split


def _no_queries(case: Case) -> None:
    path = case.data / "queries.jsonl"
    lines = [ln for ln in path.read_text().splitlines() if json.loads(ln)["segment"] != TRAIN_SEG]
    path.write_text("\n".join(lines) + "\n")


def _tile_without_views(case: Case) -> None:
    seg = _segment(case)
    seg["views"], seg["aerial"] = [], []  # no view sees any tile, no orthophoto: nothing to map them from
    _write_segment(case, seg)


def _tile_out_of_view(case: Case) -> None:
    seg = _segment(case)
    for v in seg["views"]:  # every view 1 km east of its tiles, no orthophoto
        v["world_T_cam"][0][3] += 1000.0
    seg["aerial"] = []
    _write_segment(case, seg)
    # finetune maps a tile from the views the pretraining run took (pretrain.json beside the mapper)
    (case.mapper / "pretrain.json").write_text(json.dumps({"view_margin": 16.0, "min_view_overlap": 0.0}))


def _aerial_mapper_without_orthophoto(case: Case) -> None:
    from dataclasses import replace

    from snapseg.model import MapperConfig, NeuralMapper

    NeuralMapper(replace(MapperConfig.preset("tiny"), modalities=["aerial"])).save(case.mapper)
    seg = _segment(case)
    seg["aerial"] = []  # the views are there, but this mapper does not read them
    _write_segment(case, seg)


def _zero_byte_weights(case: Case) -> None:
    (case.mapper / "mapper.safetensors").write_bytes(b"")


def _zero_byte_checkpoint(case: Case) -> None:
    (case.run / "checkpoints" / "last.ckpt").write_bytes(b"")


def _truncated_checkpoint(case: Case) -> None:
    _truncate(case.run / "checkpoints" / "last.ckpt")


def _mapper_of_another_config(case: Case) -> None:
    path = case.mapper / "mapper.json"
    meta = json.loads(path.read_text())
    meta["config"]["feature_dim"] *= 2  # the weights were saved for the original width
    path.write_text(json.dumps(meta))


def _mapper_of_other_modalities(case: Case) -> None:
    path = case.mapper / "mapper.json"
    meta = json.loads(path.read_text())
    meta["config"]["modalities"] = ["streetview"]  # the weights hold an aerial branch
    path.write_text(json.dumps(meta))


def _nothing(case: Case) -> None:
    pass


def _image0(case: Case) -> str:
    return _segment(case)["views"][0]["image"]


def _aerial_jpg(case: Case) -> str:
    return f"segments/{TRAIN_SEG}/aerial/aerial.jpg"


def _const(text: str) -> Callable[[Case], str]:
    return lambda case: text


FAULTS: dict[str, Fault] = {
    # 1. a map-view image of the train segment deleted
    "missing_image": Fault(_missing_image, _image0, r"does not exist"),
    # 2. the train segment's orthophoto (read for every map of both stages) cut to half its bytes
    "truncated_png": Fault(_truncated_png, _aerial_png, r"truncated|corrupt"),
    "truncated_jpeg": Fault(_truncated_jpeg, _aerial_jpg, r"truncated|corrupt"),
    # 3., 4. a view's pose
    "nan_pose": Fault(_nan_pose, _const(SEG_JSON), r"finite"),
    "bad_rotation": Fault(_bad_rotation, _const(SEG_JSON), r"orthonormal"),
    # 5. the train split exists but lists no segment (pretrain also: its segment has no query)
    "empty_split": Fault(_empty_split, _const("dataset.json"), r"train"),
    "no_train_queries": Fault(_no_queries, _const("queries.jsonl"), r"no query"),
    # 6. the train segment's tiles: no view sees them and there is no orthophoto
    "tile_without_views": Fault(_tile_without_views, _const(SEG_JSON), r"no view"),
    "tile_out_of_view": Fault(_tile_out_of_view, _const(SEG_JSON), r"no view"),
    "aerial_mapper_without_orthophoto": Fault(_aerial_mapper_without_orthophoto, _const(SEG_JSON), r"no aerial image"),
    # 7. finetune: zero-byte weights; pretrain: a zero-byte / truncated last.ckpt of a resumed run
    "zero_byte_weights": Fault(_zero_byte_weights, _const("mapper.safetensors"), r"empty|unreadable|not a"),
    "zero_byte_checkpoint": Fault(
        _zero_byte_checkpoint, _const("last.ckpt"), r"empty|unreadable|not a|corrupt|truncated"
    ),
    "truncated_checkpoint": Fault(_truncated_checkpoint, _const("last.ckpt"), r"unreadable|not a|corrupt|truncated"),
    # 8. finetune: mapper.json does not match mapper.safetensors; pretrain: an existing run folder rerun with
    # another model preset / another model option
    "mapper_other_config": Fault(_mapper_of_another_config, _const("mapper.safetensors"), r"match"),
    "mapper_other_modalities": Fault(_mapper_of_other_modalities, _const("mapper.safetensors"), r"match"),
    "run_other_preset": Fault(_nothing, _const("pretrain.json"), r"another config"),
    "run_other_modalities": Fault(_nothing, _const("pretrain.json"), r"another config"),
}
RUN_FOLDER_FAULTS = {"zero_byte_checkpoint", "truncated_checkpoint", "run_other_preset", "run_other_modalities"}
EXTRA_ARGS = {"run_other_preset": ["--preset", "cpu"], "run_other_modalities": ["--modalities", "aerial"]}

PRETRAIN_FAULTS = [
    "missing_image",
    "truncated_png",
    "truncated_jpeg",
    "nan_pose",
    "bad_rotation",
    "empty_split",
    "no_train_queries",
    "tile_without_views",
    "tile_out_of_view",
    "zero_byte_checkpoint",
    "truncated_checkpoint",
    "run_other_preset",
    "run_other_modalities",
]
FINETUNE_FAULTS = [
    "missing_image",
    "truncated_png",
    "truncated_jpeg",
    "nan_pose",
    "bad_rotation",
    "empty_split",
    "tile_without_views",
    "tile_out_of_view",
    "aerial_mapper_without_orthophoto",
    "zero_byte_weights",
    "mapper_other_config",
    "mapper_other_modalities",
]
# found only when a tile's inputs are loaded, i.e. in a DataLoader worker with --workers 2: pretrain's and
# finetune --from-scratch's (finetune's frozen modes load them in the main process while caching the maps)
IN_WORKER = {
    ("pretrain", False): {"truncated_png", "truncated_jpeg"},
    ("finetune", True): {
        "truncated_png",
        "truncated_jpeg",
        "tile_without_views",
        "tile_out_of_view",
        "aerial_mapper_without_orthophoto",
    },
}
LAZY = set().union(*IN_WORKER.values())
SCRATCH_FAULTS = ["missing_image", *sorted(LAZY)]


def _param(stage: str, fault: str, workers: int, scratch: bool = False):
    # cases that start a Trainer (a fault found only when a tile is loaded, a resumed run folder) cost seconds
    slow = fault in LAZY or fault in RUN_FOLDER_FAULTS
    mode = "-scratch" if scratch else ""
    return pytest.param(
        stage, fault, workers, scratch, id=f"{stage}{mode}-{fault}-w{workers}", marks=[pytest.mark.slow] if slow else []
    )


CASES = (
    [_param("pretrain", f, w) for f in PRETRAIN_FAULTS for w in (0, 2)]
    + [_param("finetune", f, w) for f in FINETUNE_FAULTS for w in (0, 2)]
    + [_param("finetune", f, w, scratch=True) for f in SCRATCH_FAULTS for w in (0, 2)]
)


def _listing(folder: Path) -> dict[str, tuple[int, int]]:
    """{relative path: (size, mtime_ns)} of every file under ``folder``."""
    return {
        p.relative_to(folder).as_posix(): (p.stat().st_size, p.stat().st_mtime_ns)
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


@pytest.fixture
def raised_here(monkeypatch) -> list[str]:
    """The InputErrors raised in this process (not those re-raised from a worker's message): forked
    DataLoader workers append to their own copy of the list."""
    raised: list[str] = []
    init = SnapsegError.__init__

    def spy(self, path, problem=None):
        init(self, path, problem)
        if problem is not None:
            raised.append(str(self))

    monkeypatch.setattr(InputError, "__init__", spy)
    return raised


@pytest.mark.usefixtures("one_thread")
@pytest.mark.parametrize(("stage", "fault", "workers", "scratch"), CASES)
def test_bad_input_gives_one_line_and_exit_2(
    stage, fault, workers, scratch, base, request, tmp_path, capfd, raised_here
):
    case = Case(tmp_path / "data", tmp_path / "mapper", tmp_path / "run", tmp_path / "out")
    shutil.copytree(base / "data", case.data)
    shutil.copytree(base / "mapper", case.mapper)
    if fault in RUN_FOLDER_FAULTS:
        shutil.copytree(request.getfixturevalue("pretrain_run"), case.run)
    spec = FAULTS[fault]
    spec.apply(case)
    before = _listing(case.run) if case.run.exists() else None
    capfd.readouterr()

    if stage == "pretrain":
        argv = [
            "pretrain",
            "--data",
            str(case.data),
            "--out",
            str(case.run),
            *PRETRAIN,
            "--workers",
            str(workers),
            *EXTRA_ARGS.get(fault, []),
        ]
    else:
        argv = [
            "finetune",
            "--data",
            str(case.data),
            "--mapper",
            str(case.mapper),
            "--out",
            str(case.out),
            *FINETUNE,
            "--workers",
            str(workers),
            *(["--from-scratch"] if scratch else []),
        ]
    status = main(argv)
    err = capfd.readouterr().err

    assert status == 2, err
    assert "Traceback" not in err, err
    lines = err.splitlines()
    assert len(lines) == 1 and err.endswith("\n"), err
    line = lines[0]
    assert line.startswith(f"snapseg {stage}: error: "), line
    assert spec.file(case) in line, line
    assert re.search(spec.problem, line), line
    if before is not None:  # an existing run folder is left exactly as it was
        assert _listing(case.run) == before, line
    elif fault not in IN_WORKER[("pretrain", False)] or stage == "finetune":  # found before anything is written
        assert not (case.run if stage == "pretrain" else case.out).exists(), line
    else:  # pretrain, found mid-epoch: no exported mapper, no checkpoint (pretrain.json and logs are by-products)
        assert not (case.run / "mapper.json").exists() and not (case.run / "checkpoints").exists(), line
    assert not list(tmp_path.glob(".*.lock")), "the output folder's lock was left behind"
    if fault in IN_WORKER.get((stage, scratch), ()):  # lazily loaded: the worker found it, or this process
        assert any(spec.file(case) in e for e in raised_here) == (workers == 0), raised_here


def test_read_image_checks_png_and_jpeg_files_are_whole(tmp_path, capfd):
    """The completeness checks behind the truncated-image cases: whole PNG/JPEG files (progressive, with data
    appended after the JPEG's end, gray, with alpha) decode as cv2.imread does; a cut, bit-flipped or empty
    file is refused with its problem, and no decoder warning reaches stderr."""
    import cv2
    import numpy as np

    from snapseg.data.images import read_image

    rgb = np.random.default_rng(0).integers(0, 256, (24, 32, 3), np.uint8)
    files = {"a.png": [], "a.jpg": [], "p.jpg": [cv2.IMWRITE_JPEG_PROGRESSIVE, 1]}
    for name, params in files.items():
        assert cv2.imwrite(str(tmp_path / name), rgb, params)
    (tmp_path / "tail.jpg").write_bytes((tmp_path / "a.jpg").read_bytes() + b"\0\0appended")
    assert cv2.imwrite(str(tmp_path / "gray.png"), rgb[..., 0])
    assert cv2.imwrite(str(tmp_path / "alpha.png"), np.dstack([rgb, rgb[..., :1]]))
    for name in [*files, "tail.jpg", "gray.png", "alpha.png"]:
        assert np.array_equal(read_image(tmp_path / name), cv2.imread(str(tmp_path / name))[..., ::-1]), name

    png = (tmp_path / "a.png").read_bytes()
    flipped = bytearray(png)
    flipped[len(png) // 2] ^= 0xFF
    bad = {
        "cut.png": (png[: len(png) // 2], "truncated PNG"),
        "flip.png": (bytes(flipped), "corrupt PNG"),
        "cut.jpg": ((tmp_path / "p.jpg").read_bytes()[:300], "truncated JPEG"),
        "empty.png": (b"", "empty file"),
        "text.png": (b"not an image", "corrupt or unknown format"),
    }
    capfd.readouterr()
    for name, (data, problem) in bad.items():
        (tmp_path / name).write_bytes(data)
        with pytest.raises(InputError, match=rf"{name}: not a readable image.*{problem}"):
            read_image(tmp_path / name)
    assert capfd.readouterr().err == ""
