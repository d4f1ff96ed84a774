"""The triangulated SIFT map of a tile for the SfM+SIFT baseline (localize.sfm.baseline, step 2).

A tile's map views -> an :class:`SfmMap`: the images are written to a temporary folder, SIFT is extracted on the
CPU (``pycolmap.extract_features``), image pairs (all pairs for at most ``SfmConfig.exhaustive_max_images``
views, else each view with its ``spatial_neighbors`` nearest by camera centre: :func:`spatial_pairs`) are
matched guided by the KNOWN poses (:func:`match_with_poses`; or, with ``guided=False``, by COLMAP's
``match_exhaustive`` / ``match_image_pairs`` and their pose-free geometric verification), and points are
triangulated with the known poses (``pycolmap.triangulate_points``: cameras and poses stay fixed).

Frames: an :class:`SfmMap` lives in its MAP frame, the world frame translated by ``-origin`` (origin = the mean
map-view camera centre).
"""

from __future__ import annotations

import itertools
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pycolmap
from PIL import Image

from snapseg.data.tensors import ViewTensors
from snapseg.geo.cameras import Camera
from snapseg.geo.geometry import Pose3

from .colmap import SfmConfig, colmap_camera, colmap_log, extraction_options, matching_options, uint8_image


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
        if len(self._descriptors) != len(self.images):
            self._descriptors = [
                pycolmap.FeatureDescriptors(
                    type=pycolmap.FeatureExtractorType.SIFT, data=np.ascontiguousarray(im.descriptors)
                )
                for im in self.images
            ]
        return self._descriptors


def camera_groups(cameras: Camera) -> list[tuple[tuple[str, tuple[float, ...], int, int], list[int]]]:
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
    matcher = pycolmap.FeatureMatcher.create(matching_options(config), pycolmap.Device.cpu)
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


def write_map_images(views: ViewTensors, img_dir: Path) -> list[str]:
    """The map views' images as PNG files map_<i>.png in ``img_dir``; returns their names."""
    names = [f"map_{i:04d}.png" for i in range(len(views))]
    for name, im in zip(names, views.images):
        Image.fromarray(uint8_image(im)).save(img_dir / name)
    return names


def extract_map_features(db_path: Path, img_dir: Path, names: list[str], cameras: Camera, config: SfmConfig) -> dict:
    """SIFT of every map image into the database, one COLMAP camera per distinct snapseg camera; returns
    image name -> the (model, params, width, height) its camera must have."""
    expected: dict[str, tuple] = {}
    for key, idx in camera_groups(cameras):
        reader = pycolmap.ImageReaderOptions()
        reader.camera_model = key[0]
        reader.camera_params = ",".join(repr(p) for p in key[1])
        pycolmap.extract_features(
            db_path,
            img_dir,
            image_names=[names[i] for i in idx],
            camera_mode=pycolmap.CameraMode.SINGLE,
            reader_options=reader,
            extraction_options=extraction_options(config),
            device=pycolmap.Device.cpu,
        )
        expected.update({names[i]: key for i in idx})
    return expected


def match_map_pairs(
    db_path: Path, work: Path, names: list[str], world_T_cam: np.ndarray, map_T_cam: np.ndarray, config: SfmConfig
) -> None:
    """Match the map image pairs (all pairs, or spatial pairs by world camera centre beyond
    ``config.exhaustive_max_images``), guided by the known poses ``map_T_cam`` or (``guided=False``) by COLMAP's
    pose-free verification."""
    n = len(names)
    pairs = (
        list(itertools.combinations(range(n), 2))
        if n <= config.exhaustive_max_images
        else spatial_pairs(world_T_cam[:, :3, 3], config.spatial_neighbors)
    )
    if config.guided:
        match_with_poses(db_path, names, map_T_cam, pairs, config)
    elif n <= config.exhaustive_max_images:
        pycolmap.match_exhaustive(db_path, matching_options=matching_options(config), device=pycolmap.Device.cpu)
    else:
        (work / "pairs.txt").write_text("".join(f"{names[i]} {names[j]}\n" for i, j in pairs))
        pycolmap.match_image_pairs(
            db_path,
            matching_options=matching_options(config),
            pairing_options=pycolmap.ImportedPairingOptions(match_list_path=str(work / "pairs.txt")),
            device=pycolmap.Device.cpu,
        )


@dataclass
class PosedDatabase:
    """The map images of a COLMAP database with their known poses, and what triangulation leaves behind:
    keypoint and verified-pair counts, per image id its descriptors (uint8) and keypoint positions."""

    reconstruction: object  # pycolmap.Reconstruction: cameras and posed images, no points
    keypoints: int
    verified_pairs: int
    descriptors: dict[int, np.ndarray]
    keypoint_xy: dict[int, np.ndarray]


def posed_database(db_path: Path, names: list[str], map_T_cam: np.ndarray, expected: dict) -> PosedDatabase:
    """A reconstruction of the database's cameras and images at their KNOWN poses (each image's camera checked
    against ``expected``), plus the database's counts, descriptors and keypoints."""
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
        return PosedDatabase(
            rec,
            int(db.num_keypoints()),
            int(db.num_verified_image_pairs()),
            {im.image_id: np.asarray(db.read_descriptors(im.image_id).data, np.uint8) for im in db_images},
            {im.image_id: np.asarray(db.read_keypoints(im.image_id), np.float64)[:, :2] for im in db_images},
        )
    finally:
        db.close()


def triangulate(rec, db_path: Path, img_dir: Path, out_dir: Path, config: SfmConfig):
    """``pycolmap.triangulate_points`` with cameras and poses fixed -> the triangulated reconstruction."""
    opts = pycolmap.IncrementalPipelineOptions()
    opts.num_threads = config.num_threads
    opts.min_num_matches = config.min_pair_matches
    opts.random_seed = config.seed
    opts.triangulation.ignore_two_view_tracks = not config.two_view_tracks
    opts.triangulation.min_angle = config.min_tri_angle
    opts.triangulation.random_seed = config.seed
    opts.mapper.filter_min_tri_angle = config.min_tri_angle
    return pycolmap.triangulate_points(
        rec, db_path, img_dir, out_dir, clear_points=True, options=opts, refine_intrinsics=False
    )


def kept_observations(tri, posed: PosedDatabase) -> tuple[np.ndarray, list[MapImage]]:
    """The triangulated points (P, 3) in the map frame and, per map image that observes any, its kept
    observations (descriptors, point indices, keypoints)."""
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
        images.append(
            MapImage(
                im.name, posed.descriptors[iid][k], np.array([o[1] for o in obs], np.int64), posed.keypoint_xy[iid][k]
            )
        )
    return points, images


def build_sfm_map(views: ViewTensors, world_T_cam: Pose3, work: Path, config: SfmConfig) -> SfmMap:
    """Triangulate a SIFT map from posed map views.

    ``views``: V images (V, 3, H, W) in [0, 1] and their cameras (V,) (as :func:`snapseg.data.tensors.load_views`);
    ``world_T_cam`` (V,): their poses, float64 preferred (``TileInputs.view_poses``); ``work``: an empty folder
    for the images, COLMAP's database and its output. Cameras and poses are fixed; only points are estimated.
    """
    t0 = time.perf_counter()
    work = Path(work)
    img_dir, out_dir = work / "images", work / "triangulated"
    img_dir.mkdir(parents=True, exist_ok=True)
    out_dir.mkdir(exist_ok=True)
    db_path = work / "database.db"
    n = len(views)
    names = write_map_images(views, img_dir)
    T = world_T_cam.matrix().detach().cpu().double().numpy().reshape(n, 4, 4)
    origin = T[:, :3, 3].mean(0)
    map_T_cam = T.copy()
    map_T_cam[:, :3, 3] -= origin
    with colmap_log(config.quiet):
        pycolmap.set_random_seed(config.seed)
        expected = extract_map_features(db_path, img_dir, names, views.cameras, config)
        match_map_pairs(db_path, work, names, T, map_T_cam, config)
        posed = posed_database(db_path, names, map_T_cam, expected)
        tri = triangulate(posed.reconstruction, db_path, img_dir, out_dir, config)
    points, images = kept_observations(tri, posed)
    return SfmMap(origin, points, images, n, posed.keypoints, posed.verified_pairs, time.perf_counter() - t0)
