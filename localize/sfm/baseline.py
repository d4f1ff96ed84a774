"""The SfM+SIFT localization baseline (``snapseg localize --solver sfm-sift``), through pycolmap.

Steps, one function or class each:

1. :func:`localize.sfm.colmap.colmap_camera` -- a snapseg :class:`~snapseg.geo.cameras.Camera` as a ``pycolmap.Camera``. Both put pixel
   (0, 0) at the top-left CORNER of the top-left pixel (snapseg/geo/cameras.py; COLMAP's models.h, see
   snapseg/importers/colmap.py, which converts the other way), so f and c are copied as they are: pinhole
   without distortion -> PINHOLE, with distortion -> OPENCV (k3 = 0) or FULL_OPENCV (k3 != 0, k4..k6 = 0),
   fisheye -> OPENCV_FISHEYE. snapseg's ``max_fov`` has no COLMAP counterpart (COLMAP projects any point in
   front of the camera).
2. :func:`localize.sfm.map.build_sfm_map` -- a tile's map views (selected and loaded as the SNAP solvers'
   maps: :func:`snapseg.data.tile_inputs.tile_inputs` with :func:`localize.evaluate.view_selection`) -> an
   :class:`~localize.sfm.map.SfmMap`: the images are written to a temporary folder,
   SIFT is extracted on the CPU (``pycolmap.extract_features``), image pairs (all pairs for at most
   ``SfmConfig.exhaustive_max_images`` views, else each view with its ``spatial_neighbors`` nearest by camera
   centre: :func:`spatial_pairs`) are matched guided by the KNOWN poses (:func:`match_with_poses`; or, with
   ``guided=False``, by COLMAP's ``match_exhaustive`` / ``match_image_pairs`` and their pose-free geometric
   verification), and points are triangulated with the known poses (``pycolmap.triangulate_points``:
   cameras and poses stay fixed).
3. :func:`localize_sfm_query` -- one query image: SIFT (the same extraction options), matched with the same
   SIFT matcher (ratio test, cross check) against each map image's kept descriptors (those with a 3D point),
   the matches lifted to 2D-3D correspondences, ``pycolmap.estimate_and_refine_absolute_pose`` (LO-RANSAC, then
   non-linear refinement) with the query's camera. Too few correspondences or inliers, or no estimate, is a
   FAILURE (the record's error is inf metres / 180 deg, never within a threshold), not a skipped query.
4. :func:`tile_T_query` -- the 6-DoF estimate projected to 3-DoF exactly as the ground truth
   (:func:`pretrain.datamodule.gt_pose`): ``tile.world_T_tile()^-1 @ gravity_frame(world_T_cam).to_pose2()``.
5. :func:`evaluate_sfm` -- the evaluation loop, yielding :class:`localize.records.QueryRecord` rows with solver
   ``sfm-sift`` and modality ``streetview`` (summary key ``sfm-sift-streetview``).

Frames: ``world`` is the dataset's world frame; an :class:`SfmMap` lives in its MAP frame, the world frame
translated by ``-origin`` (origin = the mean map-view camera centre; COLMAP gets the poses in that frame, which
keeps the numbers small and makes float32 storage of the points exact to well under a millimetre). Poses are
``a_T_b`` (snapseg.geo.geometry); COLMAP's ``cam_from_world`` is ``cam_T_map`` here.

Map storage (:meth:`SfmMap.storage_bytes`, the positioning table's "MB per tile"): what localization reads,
per KEPT OBSERVATION (a map keypoint with a triangulated 3D point): its 128-byte uint8 SIFT descriptor and a
uint32 index of its point, plus per 3D point its float32 xyz: ``12 P + 132 O`` bytes. The SNAP counterpart
is :func:`localize.summaries.neural_map_bytes`: the fp16 matching map ``Cm x rows x cols x 2`` bytes plus the validity mask at
one bit per cell.
"""

from __future__ import annotations

import itertools
import math
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pycolmap
import torch
from torch import Tensor

from snapseg.data.dataset import DatasetReader, Query
from snapseg.data.tile_inputs import tile_inputs
from snapseg.geo.cameras import Camera
from snapseg.geo.geometry import Pose2, Pose3, gravity_frame
from snapseg.geo.tiles import Tile

from ..evaluate import EvalPlan, query_truth, select_queries, view_selection
from ..records import QueryRecord
from .colmap import (
    SfmConfig,
    colmap_camera,
    colmap_log,
    extraction_options,
    matching_options,
    require_pycolmap,
    uint8_image,
)
from .map import SfmMap, build_sfm_map

SOLVER = "sfm-sift"
MODALITY = "streetview"


# --------------------------------------------------------------------------------------------
# 3. one query
# --------------------------------------------------------------------------------------------
@dataclass
class SfmQueryResult:
    """A query's estimate: ``world_T_cam`` (4, 4) float64, or None when it failed (``reason`` says why);
    SIFT keypoints, unique 2D-3D correspondences and PnP inliers; seconds (extraction + matching + PnP)."""

    world_T_cam: np.ndarray | None
    keypoints: int
    correspondences: int
    inliers: int
    seconds: float
    reason: str = ""

    @property
    def ok(self) -> bool:
        return self.world_T_cam is not None


class QueryLocalizer:
    """Localizes query images in :class:`SfmMap` s, holding the SIFT extractor and matcher (created once)."""

    def __init__(self, config: SfmConfig):
        self.config = config
        self.extractor = pycolmap.FeatureExtractor.create(extraction_options(config), pycolmap.Device.cpu)
        self.matcher = pycolmap.FeatureMatcher.create(matching_options(config), pycolmap.Device.cpu)

    def correspondences(self, smap: SfmMap, image: Tensor) -> tuple[np.ndarray, np.ndarray, int]:
        """SIFT of ``image`` (3, H, W) in [0, 1] matched with every map image's kept descriptors ->
        unique (query keypoint, 3D point) correspondences: 2D (M, 2) pixels, 3D (M, 3) in the map frame, and
        the number of query keypoints."""
        grey = pycolmap.Bitmap.from_array(uint8_image(image)).clone_as_grey()  # as extract_features reads a file
        kps, desc = self.extractor.extract(grey)
        xy = np.asarray(pycolmap.keypoints_to_matrix(kps), np.float64).reshape(-1, 4)[:, :2]
        pairs = set()
        if len(xy):
            for im, mdesc in zip(smap.images, smap.descriptor_sets()):
                m = np.asarray(self.matcher.match(None, desc, None, mdesc), np.int64).reshape(-1, 2)
                pairs.update(zip(m[:, 0].tolist(), im.point_index[m[:, 1]].tolist()))
        if not pairs:
            return np.zeros((0, 2)), np.zeros((0, 3)), len(xy)
        q, p = (np.array(v, np.int64) for v in zip(*sorted(pairs)))
        return xy[q], smap.points[p], len(xy)

    def localize(self, smap: SfmMap, image: Tensor, camera: Camera) -> SfmQueryResult:
        """world_T_cam of one query image (3, H, W) with its single camera (batch ()), or a failure."""
        t0 = time.perf_counter()
        c = self.config
        with colmap_log(c.quiet):
            p2d, p3d, nkp = self.correspondences(smap, image)

            def fail(why: str, inliers: int = 0) -> SfmQueryResult:
                return SfmQueryResult(None, nkp, len(p2d), inliers, time.perf_counter() - t0, why)

            if len(p2d) < c.min_correspondences:
                return fail(f"{len(p2d)} 2D-3D correspondences < {c.min_correspondences}")
            est = pycolmap.AbsolutePoseEstimationOptions()
            est.ransac.max_error = c.max_error
            est.ransac.random_seed = c.seed
            ref = pycolmap.AbsolutePoseRefinementOptions()
            ref.refine_focal_length = False
            ref.refine_extra_params = False
            res = pycolmap.estimate_and_refine_absolute_pose(p2d, p3d, colmap_camera(camera), est, ref)
        if res is None:
            return fail("absolute pose estimation failed")
        inliers = int(res["num_inliers"])
        if inliers < c.min_inliers:
            return fail(f"{inliers} PnP inliers < {c.min_inliers}", inliers)
        cam_T_map = np.eye(4)
        cam_T_map[:3] = np.asarray(res["cam_from_world"].matrix(), np.float64)
        world_T_cam = np.linalg.inv(cam_T_map)
        world_T_cam[:3, 3] += smap.origin
        return SfmQueryResult(world_T_cam, nkp, len(p2d), inliers, time.perf_counter() - t0)


def localize_sfm_query(smap: SfmMap, image: Tensor, camera: Camera, config: SfmConfig) -> SfmQueryResult:
    """One query image (3, H, W) in [0, 1] with its camera (batch ()) -> :class:`SfmQueryResult`."""
    return QueryLocalizer(config).localize(smap, image, camera)


# --------------------------------------------------------------------------------------------
# 4. 3-DoF
# --------------------------------------------------------------------------------------------
def tile_T_query(tile: Tile, world_T_cam: np.ndarray | Tensor) -> Pose2:
    """A 6-DoF camera pose (4, 4) world_T_cam -> the 3-DoF tile_T_q of the ground truth (float32):
    ``tile.world_T_tile()^-1 @ gravity_frame(world_T_cam).to_pose2()`` (as :func:`pretrain.datamodule.gt_pose`)."""
    pose = Pose3.from_matrix(torch.as_tensor(np.asarray(world_T_cam), dtype=torch.float64))
    return (tile.world_T_tile(torch.float64).inverse() @ gravity_frame(pose).to_pose2()).to(torch.float32)


# --------------------------------------------------------------------------------------------
# 5. evaluation
# --------------------------------------------------------------------------------------------
def estimate_fields(tile: Tile, res: SfmQueryResult, gt: Pose2) -> dict:
    """The record fields of a query's estimate: errors and predicted pose in the tile frame; a failure has
    err_m = inf, err_deg = 180 and NaN predicted pose."""
    if not res.ok:
        return dict(err_m=math.inf, err_deg=180.0, pred_x=math.nan, pred_y=math.nan, pred_yaw_deg=math.nan)
    pose = tile_T_query(tile, res.world_T_cam)
    dt, dr = pose.error(gt)
    return dict(
        err_m=float(dt),
        err_deg=float(dr),
        pred_x=float(pose.t[0]),
        pred_y=float(pose.t[1]),
        pred_yaw_deg=math.degrees(float(pose.angle)),
    )


def evaluate_sfm(
    reader: DatasetReader,
    plan: EvalPlan,
    config: SfmConfig | None = None,
    progress=None,
    on_map=None,
    workdir: Path | None = None,
) -> Iterator[QueryRecord]:
    """Localize every selected query of ``plan`` (a :class:`localize.evaluate.EvalPlan`: split, query cap, map
    view selection) with the SfM+SIFT baseline -> :class:`localize.records.QueryRecord` rows (solver
    ``sfm-sift``, modality ``streetview``, score = PnP inliers).

    One map per tile (built in a temporary folder under ``workdir``, removed after its queries); queries of a
    tile without map views are skipped, as the SNAP ``streetview`` variant skips them. A failed query has
    err_m = inf, err_deg = 180 and NaN predicted pose. ``seconds`` = extraction + matching + PnP of the query,
    ``map_seconds`` = the map's build. ``progress()`` once per query, ``on_map(segment, tile, "sfm-sift",
    smap)`` once per map.
    """
    require_pycolmap()
    config = config or SfmConfig()
    queries = select_queries(reader, plan.split, plan.max_queries)
    localizer = QueryLocalizer(config)
    for (segment_id, tile_id), group in itertools.groupby(queries, key=lambda q: (q.segment, q.tile)):
        group = list(group)
        inputs = tile_inputs(reader, segment_id, tile_id, view_selection(plan), (MODALITY,), queries=group)
        if not inputs.has_views:
            for _ in group:
                if progress is not None:
                    progress()
            continue
        with tempfile.TemporaryDirectory(prefix="sfm-", dir=workdir) as tmp:
            smap = build_sfm_map(inputs.views, inputs.view_poses, Path(tmp), config)
        if on_map is not None:
            on_map(segment_id, tile_id, SOLVER, smap)
        for q in group:
            yield sfm_record(localizer, smap, q, inputs)
            if progress is not None:
                progress()


def sfm_record(localizer: QueryLocalizer, smap: SfmMap, q: Query, inputs) -> QueryRecord:
    """The record of one query localized in its tile's SfM map."""
    qv, gt, shared = query_truth(q, inputs)
    res = localizer.localize(smap, qv.images[0], qv.cameras[0])
    return QueryRecord(
        **shared,
        **estimate_fields(inputs.tile, res, gt),
        solver=SOLVER,
        modality=MODALITY,
        score=float(res.inliers),
        seconds=res.seconds,
        map_seconds=smap.seconds,
    )
