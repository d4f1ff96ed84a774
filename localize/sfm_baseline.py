"""The SfM+SIFT localization baseline (``snapseg localize --solver sfm-sift``), through pycolmap.

Steps, one function or class each:

1. :func:`colmap_camera` -- a snapseg :class:`~snapseg.geo.cameras.Camera` as a ``pycolmap.Camera``. Both put pixel
   (0, 0) at the top-left CORNER of the top-left pixel (snapseg/geo/cameras.py; COLMAP's models.h, see
   snapseg/importers/colmap.py, which converts the other way), so f and c are copied as they are: pinhole
   without distortion -> PINHOLE, with distortion -> OPENCV (k3 = 0) or FULL_OPENCV (k3 != 0, k4..k6 = 0),
   fisheye -> OPENCV_FISHEYE. snapseg's ``max_fov`` has no COLMAP counterpart (COLMAP projects any point in
   front of the camera).
2. :func:`build_sfm_map` -- a tile's map views (selected as the SNAP solvers select them:
   :func:`localize.evaluate.tile_maps`) -> an :class:`SfmMap`: the images are written to a temporary folder,
   SIFT is extracted on the CPU (``pycolmap.extract_features``), image pairs (all pairs for at most
   ``SfmConfig.exhaustive_max_images`` views, else each view with its ``spatial_neighbors`` nearest by camera
   centre: :func:`spatial_pairs`) are matched guided by the KNOWN poses (:func:`match_with_poses`; or, with
   ``guided=False``, by COLMAP's ``match_exhaustive`` / ``match_image_pairs`` and their pose-free geometric
   verification), and points are triangulated with the known poses (``pycolmap.triangulate_points``:
   cameras and poses stay fixed).
3. :func:`localize_query` -- one query image: SIFT (the same extraction options), matched with the same
   SIFT matcher (ratio test, cross check) against each map image's kept descriptors (those with a 3D point),
   the matches lifted to 2D-3D correspondences, ``pycolmap.estimate_and_refine_absolute_pose`` (LO-RANSAC, then
   non-linear refinement) with the query's camera. Too few correspondences or inliers, or no estimate, is a
   FAILURE (the record's error is inf metres / 180 deg, never within a threshold), not a skipped query.
4. :func:`tile_T_query` -- the 6-DoF estimate projected to 3-DoF exactly as the ground truth
   (:func:`pretrain.datamodule.gt_pose`): ``tile.world_T_tile()^-1 @ gravity_frame(world_T_cam).to_pose2()``.
5. :func:`evaluate_sfm` -- the evaluation loop, yielding :class:`localize.evaluate.QueryRecord` rows with solver
   ``sfm-sift`` and modality ``streetview`` (summary key ``sfm-sift-streetview``).

Frames: ``world`` is the dataset's world frame; an :class:`SfmMap` lives in its MAP frame, the world frame
translated by ``-origin`` (origin = the mean map-view camera centre; COLMAP gets the poses in that frame, which
keeps the numbers small and makes float32 storage of the points exact to well under a millimetre). Poses are
``a_T_b`` (snapseg.geo.geometry); COLMAP's ``cam_from_world`` is ``cam_T_map`` here.

Map storage (:meth:`SfmMap.storage_bytes`, the positioning table's "MB per tile"): what localization reads,
per KEPT OBSERVATION (a map keypoint with a triangulated 3D point): its 128-byte uint8 SIFT descriptor and a
uint32 index of its point, plus per 3D point its float32 xyz: ``12 P + 132 O`` bytes. The SNAP counterpart
is :func:`neural_map_bytes`: the fp16 matching map ``Cm x rows x cols x 2`` bytes plus the validity mask at
one bit per cell.
"""

from __future__ import annotations

import contextlib
import itertools
import math
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from snapseg.data.dataset import DatasetReader
from snapseg.data.tensors import ViewTensors
from snapseg.geo.cameras import Camera
from snapseg.geo.geometry import Pose2, Pose3, gravity_frame
from snapseg.geo.tiles import Tile

SOLVER = "sfm-sift"
MODALITY = "streetview"


@dataclass
class SfmConfig:
    """Settings of the SfM+SIFT baseline (COLMAP's defaults unless said)."""

    max_features: int = 8192  # SIFT features per image
    first_octave: int = -1  # -1: SIFT starts on the 2x upsampled image (COLMAP's default)
    peak_threshold: float = 0.02 / 3  # SIFT detection threshold (COLMAP's default)
    max_ratio: float = 0.8  # matching: Lowe's ratio test
    max_distance: float = 0.7  # matching: largest descriptor distance
    cross_check: bool = True  # matching: mutual nearest neighbours only
    guided: bool = True  # map pairs: matching guided by the known poses (else COLMAP's pose-free verification)
    epipolar_max_error: float = 4.0  # guided matching: largest distance to the epipolar line, pixels
    exhaustive_max_images: int = 30  # match all pairs up to this many map views, else spatial pairs
    spatial_neighbors: int = 10  # spatial matching: nearest map views (by camera centre) paired with each
    min_pair_matches: int = 3  # triangulation ignores image pairs with fewer matches (COLMAP: 15)
    min_tri_angle: float = 1.5  # degrees: smallest triangulation angle (COLMAP's default)
    two_view_tracks: bool = True  # keep points seen by two views only (COLMAP drops them by default)
    min_correspondences: int = 6  # a query with fewer 2D-3D correspondences fails
    min_inliers: int = 6  # a pose with fewer PnP inliers fails
    max_error: float = 4.0  # PnP RANSAC inlier threshold, pixels (COLMAP: 12, for megapixel images)
    num_threads: int = -1  # COLMAP threads (-1: all cores)
    seed: int = 0  # RANSAC and triangulation seed
    quiet: bool = True  # silence COLMAP's INFO log while running

    def __post_init__(self):
        if self.exhaustive_max_images < 2 or self.spatial_neighbors < 1:
            raise ValueError("exhaustive_max_images must be >= 2 and spatial_neighbors >= 1")
        if self.min_correspondences < 4 or self.min_inliers < 4:
            raise ValueError("min_correspondences and min_inliers must be >= 4 (absolute pose needs 4 points)")


# --------------------------------------------------------------------------------------------
# 1. cameras
# --------------------------------------------------------------------------------------------
def colmap_model(cam: Camera) -> tuple[str, list[float]]:
    """A single snapseg camera (batch ()) -> (COLMAP model name, its params in COLMAP's order).

    The corner pixel convention is COLMAP's, so fx, fy, cx, cy map directly. Pinhole: no distortion ->
    PINHOLE [fx, fy, cx, cy]; else OPENCV [.., k1, k2, p1, p2] (k3 = 0) or FULL_OPENCV [.., k1, k2, p1, p2, k3,
    0, 0, 0] (COLMAP's rational model with zero denominator terms = snapseg's k1, k2, p1, p2, k3 model).
    Fisheye (Kannala-Brandt, equidistant) -> OPENCV_FISHEYE [fx, fy, cx, cy, k1, k2, k3, k4].
    """
    if cam.shape != torch.Size([]):
        raise ValueError(f"expected a single camera, got a batch of shape {tuple(cam.shape)}")
    fx, fy = (float(v) for v in cam.f.double())
    cx, cy = (float(v) for v in cam.c.double())
    dist = [float(v) for v in cam.dist.double()]
    if cam.model == "fisheye":
        return "OPENCV_FISHEYE", [fx, fy, cx, cy, *dist]
    if not any(dist):
        return "PINHOLE", [fx, fy, cx, cy]
    k1, k2, p1, p2, k3 = dist
    if k3 == 0.0:
        return "OPENCV", [fx, fy, cx, cy, k1, k2, p1, p2]
    return "FULL_OPENCV", [fx, fy, cx, cy, k1, k2, p1, p2, k3, 0.0, 0.0, 0.0]


def colmap_camera(cam: Camera, camera_id: int = 1):
    """A single snapseg camera (batch ()) -> ``pycolmap.Camera`` (:func:`colmap_model`; size rounded to pixels)."""
    import pycolmap

    model, params = colmap_model(cam)
    w, h = (int(round(float(v))) for v in cam.size)
    return pycolmap.Camera(model=model, width=w, height=h, params=params, camera_id=camera_id)


def uint8_image(image: Tensor) -> np.ndarray:
    """(3, H, W) float image in [0, 1] (snapseg.data.tensors.image_tensor) -> (H, W, 3) uint8 RGB, contiguous."""
    a = (image.detach().cpu().float().clamp(0, 1) * 255).round().to(torch.uint8).permute(1, 2, 0)
    return np.ascontiguousarray(a.numpy())


def require_pycolmap():
    """pycolmap, checked to have the 4.x API this module uses (rigs and frames, in-memory SIFT, guided
    matching with cameras); RuntimeError naming the installed version otherwise."""
    import pycolmap

    need = [
        (pycolmap.Reconstruction, "add_image_with_trivial_frame"),
        (pycolmap, "FeatureExtractor"),
        (pycolmap, "FeatureMatcher"),
        (pycolmap.Bitmap, "from_array"),
    ]
    if not all(hasattr(obj, name) for obj, name in need):
        raise RuntimeError(f"the sfm-sift baseline needs pycolmap 4.x, found {getattr(pycolmap, '__version__', '?')}")
    return pycolmap


@contextlib.contextmanager
def _colmap_log(quiet: bool):
    """COLMAP logs every step at INFO to stderr; keep warnings and errors only while ``quiet``."""
    import pycolmap

    if not quiet:
        yield
        return
    old = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = max(int(old), int(pycolmap.logging.WARNING))
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = old


def _extraction_options(config: SfmConfig):
    import pycolmap

    o = pycolmap.FeatureExtractionOptions()
    o.use_gpu = False
    o.num_threads = config.num_threads
    o.sift.max_num_features = config.max_features
    o.sift.first_octave = config.first_octave
    o.sift.peak_threshold = config.peak_threshold
    return o


def _matching_options(config: SfmConfig):
    import pycolmap

    o = pycolmap.FeatureMatchingOptions()
    o.use_gpu = False
    o.num_threads = config.num_threads
    o.sift.max_ratio = config.max_ratio
    o.sift.max_distance = config.max_distance
    o.sift.cross_check = config.cross_check
    return o


# --------------------------------------------------------------------------------------------
# 2. the triangulated map of a tile
# --------------------------------------------------------------------------------------------
@dataclass
class MapImage:
    """One map view's kept observations: descriptors (O_i, 128) uint8 and the index (O_i,) of each one's
    3D point in :attr:`SfmMap.points`; ``keypoints`` (O_i, 2) pixel positions (diagnostics, not stored)."""

    name: str
    descriptors: np.ndarray
    point_index: np.ndarray
    keypoints: np.ndarray


@dataclass
class SfmMap:
    """A tile's triangulated SIFT map.

    ``origin`` (3,) float64: the world position of the map frame's origin; ``points`` (P, 3) float64: the 3D
    points in the map frame (world - origin); ``images``: the map views that observe at least one point;
    ``views``: map views used; ``keypoints``: SIFT keypoints extracted over all of them; ``verified_pairs``:
    image pairs with a verified two-view geometry; ``seconds``: build time (image writing, extraction,
    matching, triangulation).
    """

    origin: np.ndarray
    points: np.ndarray
    images: list[MapImage]
    views: int
    keypoints: int
    verified_pairs: int
    seconds: float = 0.0
    _descriptors: list = field(default_factory=list, repr=False)  # pycolmap.FeatureDescriptors per image

    @property
    def observations(self) -> int:
        return int(sum(len(im.point_index) for im in self.images))

    def storage_bytes(self) -> int:
        """Bytes a stored map needs to localize: per 3D point float32 xyz (12), per kept observation a 128-byte
        SIFT descriptor and a uint32 point index (132): ``12 P + 132 O``."""
        return 12 * len(self.points) + (128 + 4) * self.observations

    def descriptor_sets(self) -> list:
        """``pycolmap.FeatureDescriptors`` of every map image (built once)."""
        import pycolmap

        if len(self._descriptors) != len(self.images):
            self._descriptors = [
                pycolmap.FeatureDescriptors(
                    type=pycolmap.FeatureExtractorType.SIFT, data=np.ascontiguousarray(im.descriptors)
                )
                for im in self.images
            ]
        return self._descriptors


def neural_map_bytes(nmap) -> int:
    """Bytes of a SNAP neural map as stored to localize: the fp16 matching map (Cm, rows, cols) -- what the
    solvers read -- plus its validity mask (rows, cols) at one bit per cell:
    ``Cm rows cols 2 + ceil(rows cols / 8)``."""
    cm, rows, cols = (int(v) for v in nmap.matching.shape)
    return cm * rows * cols * 2 + math.ceil(rows * cols / 8)


def _camera_groups(cameras: Camera) -> list[tuple[tuple[str, tuple[float, ...], int, int], list[int]]]:
    """Map views grouped by identical COLMAP camera (model, params, width, height), in first-seen order."""
    groups: dict[tuple, list[int]] = {}
    for i in range(cameras.shape[0]):
        cam = colmap_camera(cameras[i])
        key = (cam.model.name, tuple(float(p) for p in cam.params), int(cam.width), int(cam.height))
        groups.setdefault(key, []).append(i)
    return list(groups.items())


def spatial_pairs(centres: np.ndarray, neighbors: int) -> list[tuple[int, int]]:
    """Image pairs (i < j) of each view with its ``neighbors`` nearest others by camera centre (V, 3)."""
    d = np.linalg.norm(centres[:, None] - centres[None], axis=-1)
    np.fill_diagonal(d, np.inf)
    k = min(neighbors, len(centres) - 1)
    pairs = set()
    for i in range(len(centres)):
        for j in np.argsort(d[i], kind="stable")[:k]:
            pairs.add((min(i, int(j)), max(i, int(j))))
    return sorted(pairs)


def match_with_poses(
    db_path: Path, names: list[str], map_T_cam: np.ndarray, pairs: list[tuple[int, int]], config: SfmConfig
) -> int:
    """Match the image ``pairs`` (indices into ``names``) of a COLMAP database whose features are extracted,
    guided by the KNOWN poses ``map_T_cam`` (V, 4, 4): the essential matrix of each pair's relative pose
    restricts every keypoint's candidates to those within ``config.epipolar_max_error`` pixels of its epipolar
    line (COLMAP's guided matching, on normalised coordinates, so lens distortion is handled), then the
    ratio test and cross check. The matches are written as the pairs' verified (CALIBRATED) two-view
    geometries, which is what triangulation reads. Returns the number of pairs with matches."""
    import pycolmap

    matcher = pycolmap.FeatureMatcher.create(_matching_options(config), pycolmap.Device.cpu)
    db = pycolmap.Database.open(db_path)
    try:
        images = {im.name: im for im in db.read_all_images()}
        cams = {c.camera_id: c for c in db.read_all_cameras()}
        feats = {}
        for name, im in images.items():
            k = np.asarray(db.read_keypoints(im.image_id), np.float32).reshape(-1, 6)[:, :2]
            kp = pycolmap.keypoints_from_matrix(
                np.ascontiguousarray(np.c_[k, np.ones((len(k), 1), np.float32), np.zeros((len(k), 1), np.float32)])
            )
            feats[name] = (kp, db.read_descriptors(im.image_id), cams[im.camera_id], im.image_id)
        matched = 0
        for i, j in pairs:
            kp1, d1, c1, id1 = feats[names[i]]
            kp2, d2, c2, id2 = feats[names[j]]
            if len(kp1) == 0 or len(kp2) == 0:
                continue
            cam2_T_cam1 = np.linalg.inv(map_T_cam[j]) @ map_T_cam[i]
            rel = pycolmap.Rigid3d(cam2_T_cam1[:3])
            tvg = pycolmap.TwoViewGeometry(
                config=pycolmap.TwoViewGeometryConfiguration.CALIBRATED,
                E=pycolmap.essential_matrix_from_pose(rel),
                cam2_from_cam1=rel,
            )
            matcher.match_guided(config.epipolar_max_error, kp1, d1, c1, kp2, d2, c2, tvg)
            m = np.asarray(tvg.inlier_matches, np.uint32).reshape(-1, 2)
            if len(m) == 0:
                continue
            db.write_matches(id1, id2, m)
            db.write_two_view_geometry(id1, id2, tvg)
            matched += 1
    finally:
        db.close()
    return matched


def build_sfm_map(views: ViewTensors, world_T_cam: Pose3, work: Path, config: SfmConfig) -> SfmMap:
    """Triangulate a SIFT map from posed map views.

    ``views``: V images (V, 3, H, W) in [0, 1] and their cameras (V,) (as :func:`snapseg.data.tensors.load_views`);
    ``world_T_cam`` (V,): their poses, float64 preferred (``TileMaps.view_poses``); ``work``: an empty folder
    for the images, COLMAP's database and its output. Cameras and poses are fixed; only points are estimated.
    """
    import pycolmap
    from PIL import Image

    t0 = time.perf_counter()
    work = Path(work)
    img_dir, out_dir = work / "images", work / "triangulated"
    img_dir.mkdir(parents=True, exist_ok=True)
    out_dir.mkdir(exist_ok=True)
    db_path = work / "database.db"
    n = len(views)
    names = [f"map_{i:04d}.png" for i in range(n)]
    for name, im in zip(names, views.images):
        Image.fromarray(uint8_image(im)).save(img_dir / name)
    T = world_T_cam.matrix().detach().cpu().double().numpy().reshape(n, 4, 4)
    origin = T[:, :3, 3].mean(0)
    map_T_cam = T.copy()
    map_T_cam[:, :3, 3] -= origin

    with _colmap_log(config.quiet):
        pycolmap.set_random_seed(config.seed)
        expected: dict[str, tuple] = {}
        for key, idx in _camera_groups(views.cameras):  # one COLMAP camera per distinct camera
            reader = pycolmap.ImageReaderOptions()
            reader.camera_model = key[0]
            reader.camera_params = ",".join(repr(p) for p in key[1])
            pycolmap.extract_features(
                db_path,
                img_dir,
                image_names=[names[i] for i in idx],
                camera_mode=pycolmap.CameraMode.SINGLE,
                reader_options=reader,
                extraction_options=_extraction_options(config),
                device=pycolmap.Device.cpu,
            )
            expected.update({names[i]: key for i in idx})
        pairs = (
            list(itertools.combinations(range(n), 2))
            if n <= config.exhaustive_max_images
            else spatial_pairs(T[:, :3, 3], config.spatial_neighbors)
        )
        if config.guided:
            match_with_poses(db_path, names, map_T_cam, pairs, config)
        elif n <= config.exhaustive_max_images:
            pycolmap.match_exhaustive(db_path, matching_options=_matching_options(config), device=pycolmap.Device.cpu)
        else:
            (work / "pairs.txt").write_text("".join(f"{names[i]} {names[j]}\n" for i, j in pairs))
            pycolmap.match_image_pairs(
                db_path,
                matching_options=_matching_options(config),
                pairing_options=pycolmap.ImportedPairingOptions(match_list_path=str(work / "pairs.txt")),
                device=pycolmap.Device.cpu,
            )

        db = pycolmap.Database.open(db_path)
        try:
            rec = pycolmap.Reconstruction()
            for cam in db.read_all_cameras():
                rec.add_camera_with_trivial_rig(cam)
            db_images = db.read_all_images()
            for im in db_images:
                cam = rec.cameras[im.camera_id]
                got = (cam.model.name, tuple(float(p) for p in cam.params), int(cam.width), int(cam.height))
                if got != expected[im.name]:
                    raise RuntimeError(f"COLMAP gave {im.name} the camera {got}, expected {expected[im.name]}")
                cam_T_map = np.linalg.inv(map_T_cam[names.index(im.name)])
                rec.add_image_with_trivial_frame(
                    pycolmap.Image(name=im.name, camera_id=im.camera_id, image_id=im.image_id),
                    pycolmap.Rigid3d(cam_T_map[:3]),
                )
            keypoints = int(db.num_keypoints())
            verified = int(db.num_verified_image_pairs())
            descriptors = {im.image_id: np.asarray(db.read_descriptors(im.image_id).data, np.uint8) for im in db_images}
            kps = {im.image_id: np.asarray(db.read_keypoints(im.image_id), np.float64)[:, :2] for im in db_images}
        finally:
            db.close()

        opts = pycolmap.IncrementalPipelineOptions()
        opts.num_threads = config.num_threads
        opts.min_num_matches = config.min_pair_matches
        opts.random_seed = config.seed
        opts.triangulation.ignore_two_view_tracks = not config.two_view_tracks
        opts.triangulation.min_angle = config.min_tri_angle
        opts.triangulation.random_seed = config.seed
        opts.mapper.filter_min_tri_angle = config.min_tri_angle
        tri = pycolmap.triangulate_points(
            rec, db_path, img_dir, out_dir, clear_points=True, options=opts, refine_intrinsics=False
        )

    pids = sorted(int(p) for p in tri.points3D)
    index = {p: k for k, p in enumerate(pids)}
    points = np.array([tri.points3D[p].xyz for p in pids], np.float64).reshape(-1, 3)
    images = []
    for iid in sorted(tri.images):
        im = tri.images[iid]
        obs = [(k, index[int(p.point3D_id)]) for k, p in enumerate(im.points2D) if p.has_point3D()]
        if not obs:
            continue
        k = np.array([o[0] for o in obs], np.int64)
        images.append(MapImage(im.name, descriptors[iid][k], np.array([o[1] for o in obs], np.int64), kps[iid][k]))
    return SfmMap(origin, points, images, n, keypoints, verified, time.perf_counter() - t0)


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
        import pycolmap

        self.config = config
        self.extractor = pycolmap.FeatureExtractor.create(_extraction_options(config), pycolmap.Device.cpu)
        self.matcher = pycolmap.FeatureMatcher.create(_matching_options(config), pycolmap.Device.cpu)

    def correspondences(self, smap: SfmMap, image: Tensor) -> tuple[np.ndarray, np.ndarray, int]:
        """SIFT of ``image`` (3, H, W) in [0, 1] matched with every map image's kept descriptors ->
        unique (query keypoint, 3D point) correspondences: 2D (M, 2) pixels, 3D (M, 3) in the map frame, and
        the number of query keypoints."""
        import pycolmap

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
        import pycolmap

        t0 = time.perf_counter()
        c = self.config
        with _colmap_log(c.quiet):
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


def localize_query(smap: SfmMap, image: Tensor, camera: Camera, config: SfmConfig) -> SfmQueryResult:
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
class _ViewCollector:
    """Stands in for the NeuralMapper in :func:`localize.evaluate.tile_maps`, so that the SfM map gets the very
    views the SNAP solvers map (same selection, same loading): its "map" is the loaded ViewTensors."""

    def build_map(self, tile, views, aerial):
        return views


def evaluate_sfm(
    reader: DatasetReader,
    plan,
    config: SfmConfig | None = None,
    progress=None,
    on_map=None,
    workdir: Path | None = None,
) -> Iterator:
    """Localize every selected query of ``plan`` (a :class:`localize.evaluate.EvalPlan`: split, query cap, map
    view selection) with the SfM+SIFT baseline -> :class:`localize.evaluate.QueryRecord` rows (solver
    ``sfm-sift``, modality ``streetview``, score = PnP inliers).

    One map per tile (built in a temporary folder under ``workdir``, removed after its queries); queries of a
    tile without map views are skipped, as the SNAP ``streetview`` variant skips them. A failed query has
    err_m = inf, err_deg = 180 and NaN predicted pose. ``seconds`` = extraction + matching + PnP of the query,
    ``map_seconds`` = the map's build. ``progress()`` once per query, ``on_map(segment, tile, "sfm-sift",
    smap)`` once per map.
    """
    from .evaluate import QueryRecord, _query_truth, select_queries, tile_maps

    require_pycolmap()
    config = config or SfmConfig()
    queries = select_queries(reader, plan.split, plan.max_queries)
    view_plan = replace(plan, variants=[MODALITY])
    localizer = QueryLocalizer(config)
    cpu = torch.device("cpu")
    for (segment_id, tile_id), group in itertools.groupby(queries, key=lambda q: (q.segment, q.tile)):
        group = list(group)
        maps = tile_maps(reader, _ViewCollector(), view_plan, segment_id, tile_id, cpu)
        if MODALITY not in maps.maps:
            for _ in group:
                if progress is not None:
                    progress()
            continue
        views = maps.maps[MODALITY][0]
        tile = reader.segment(segment_id).tile(tile_id).tile
        with tempfile.TemporaryDirectory(prefix="sfm-", dir=workdir) as tmp:
            smap = build_sfm_map(views, maps.view_poses, Path(tmp), config)
        if on_map is not None:
            on_map(segment_id, tile_id, SOLVER, smap)
        for q in group:
            qv, gt, shared = _query_truth(reader, q, maps)
            res = localizer.localize(smap, qv.images[0], qv.cameras[0])
            if res.ok:
                pose = tile_T_query(tile, res.world_T_cam)
                dt, dr = pose.error(gt)
                est = dict(
                    err_m=float(dt),
                    err_deg=float(dr),
                    pred_x=float(pose.t[0]),
                    pred_y=float(pose.t[1]),
                    pred_yaw_deg=math.degrees(float(pose.angle)),
                )
            else:
                est = dict(err_m=math.inf, err_deg=180.0, pred_x=math.nan, pred_y=math.nan, pred_yaw_deg=math.nan)
            yield QueryRecord(
                **shared,
                **est,
                solver=SOLVER,
                modality=MODALITY,
                score=float(res.inliers),
                seconds=res.seconds,
                map_seconds=smap.seconds,
            )
            if progress is not None:
                progress()
