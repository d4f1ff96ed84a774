"""NeuralMapper: ground-level + aerial encoders, cell-wise max fusion, matching head; save/load."""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import torch
import torch.nn.functional as F
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint

from snapseg.data.tensors import AerialTensor, ViewTensors
from snapseg.geo.cameras import Camera
from snapseg.geo.geometry import gravity_frame
from snapseg.geo.tiles import Tile
from snapseg.infra.atomic import atomic_path, read_json, write_text
from snapseg.infra.errors import InputError

from .aerial import AerialBranch
from .config import MODALITIES, MapperConfig
from .frozen_cache import FrozenPrefixCache
from .image_encoder import ImageEncoder
from .query import query_grid
from .streetview import ColumnLifter

WEIGHTS, CONFIG = "mapper.safetensors", "mapper.json"


@dataclass
class NeuralMap:
    """A tile's neural map: features (C, rows, cols), valid (rows, cols), matching (Cm, rows, cols).
    ``planes``: each modality's own plane before fusion and dropout, {name: (features, valid)} (at train time
    without a plane that dropout removed before encoding it: :meth:`NeuralMapper.build_map`)."""

    features: Tensor
    valid: Tensor
    matching: Tensor
    tile: Tile
    planes: dict[str, tuple[Tensor, Tensor]] = field(default_factory=dict)


@dataclass
class QueryBEV:
    """A query's BEV: points (N, 2) gravity-frame xy, features (N, C), valid (N,), matching (N, Cm)."""

    points: Tensor
    features: Tensor
    valid: Tensor
    matching: Tensor


def _resize_camera(cam: Camera, sx: float, sy: float) -> Camera:
    s = torch.tensor([sx, sy], dtype=cam.f.dtype, device=cam.f.device)
    return replace(cam, size=cam.size * s, f=cam.f * s, c=cam.c * s)


class NeuralMapper(nn.Module):
    def __init__(self, config: MapperConfig, backbone_weights: bool = True):
        """Weights drawn from the global torch RNG, then (``backbone_weights``) the backbones filled from
        config.backbone_weights / aerial_weights (:meth:`load_backbones`)."""
        super().__init__()
        self.config = config
        c = config
        self.image_encoder = ImageEncoder(c.image_spec, c.feature_dim, c.depth_bins, c.checkpoint_backbones)
        self.lifter = ColumnLifter(c)
        self.aerial = AerialBranch(c) if "aerial" in c.modalities else None
        self.matching_head = nn.Linear(c.feature_dim, c.matching_dim)
        std = math.sqrt((1 / math.sqrt(c.matching_dim)) / c.feature_dim) / 0.87962566
        nn.init.trunc_normal_(self.matching_head.weight, std=std, a=-2 * std, b=2 * std)
        nn.init.zeros_(self.matching_head.bias)
        if backbone_weights:
            self.load_backbones()

    @classmethod
    def fresh(cls, config: MapperConfig, seed: int, backbone_weights: bool = True) -> NeuralMapper:
        """A mapper of ``config`` with freshly initialised weights drawn from ``seed``, then (``backbone_weights``)
        its backbones filled from config.backbone_weights / aerial_weights: with the pretraining run's seed, the
        mapper exactly as pretraining started (the ImageNet-init control); without, every weight fresh (the
        random-init control). The global torch RNG is left as it was."""
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            return cls(config, backbone_weights)

    def load_backbones(self) -> dict[str, str | None]:
        """Fill the backbones from config.backbone_weights and aerial_weights (strict; an InputError names the
        file and the tensors that do not fit). Returns {"streetview": file or None, "aerial": ...}."""
        out = {"streetview": self.image_encoder.load_backbone()}
        if self.aerial is not None:
            out["aerial"] = self.aerial.encoder.load_backbone()
        return out

    def use_frozen_cache(self, cache: FrozenPrefixCache | None) -> None:
        """Read the outputs of both encoders' frozen backbone units from ``cache`` (None: compute them every
        time); a mapper without frozen units is unaffected."""
        self.image_encoder.frozen_cache = cache
        if self.aerial is not None:
            self.aerial.encoder.frozen_cache = cache

    @property
    def device(self) -> torch.device:
        return self.matching_head.weight.device

    # --- encoders ------------------------------------------------------------------------------
    def encode_views(self, views: ViewTensors) -> tuple[Tensor, Tensor, Camera]:
        """Images -> stride-4 features (V, C, h, w), depth scores (V, D, h, w), feature-map cameras (V,)."""
        images = views.images.to(self.device)
        cams = views.cameras.to(self.device)
        s = self.config.image_scale
        if s != 1.0:
            h, w = images.shape[-2:]
            nh, nw = max(1, round(h * s)), max(1, round(w * s))
            images = F.interpolate(images, size=(nh, nw), mode="bilinear", align_corners=False, antialias=s < 1)
            cams = _resize_camera(cams, nw / w, nh / h)
        n = self.config.encoder_chunk
        if n > 0 and torch.is_grad_enabled() and images.shape[0] > n:
            outs = [
                checkpoint(self.image_encoder, images[i : i + n], use_reentrant=False)
                for i in range(0, images.shape[0], n)
            ]
            feats, scores = torch.cat([o[0] for o in outs]), torch.cat([o[1] for o in outs])
        else:
            feats, scores = self.image_encoder(images)
        return feats, scores, cams.scale(self.image_encoder.stride)

    def _planes(self, cam_z: Tensor | float, z_offset: float = 0.0) -> Tensor:
        """Heights of the lifted points of a column: the height_planes planes from z_below under ``cam_z``
        (shifted by ``z_offset``), or the one fixed-height plane (fixed_plane_below; never shifted)."""
        c = self.config
        if c.fixed_plane_below is not None:
            return torch.as_tensor(cam_z, dtype=torch.float32, device=self.device).reshape(1) - c.fixed_plane_below
        k = torch.arange(c.height_planes, dtype=torch.float32, device=self.device)
        return cam_z - c.z_below + z_offset + (k + 0.5) * c.plane_spacing

    def streetview_plane(self, tile: Tile, views: ViewTensors) -> tuple[Tensor, Tensor]:
        """(C, rows, cols) features and (rows, cols) validity lifted from the map views."""
        feats, scores, cams = self.encode_views(views)
        tile3 = tile.world_T_tile(torch.float64).to_pose3()
        F_T_cam = (tile3.inverse() @ views.world_T_cam.to(torch.float64)).to(torch.float32).to(self.device)
        z = self._planes(F_T_cam.t[:, 2].median())
        xy = torch.as_tensor(tile.cell_centers("tile", dtype="float32"), device=self.device).reshape(-1, 2)
        f, valid = self.lifter(xy, z, feats, scores, cams, F_T_cam)
        rows, cols = tile.shape
        return f.T.reshape(-1, rows, cols), valid.reshape(rows, cols)

    def match(self, features: Tensor, valid: Tensor) -> Tensor:
        """(..., C) features -> (..., Cm) L2-normalised matching features, 0 where invalid or tiny."""
        m = self.matching_head(features).float()
        n = m.norm(dim=-1, keepdim=True)
        m = torch.where(n < 1e-5, torch.zeros_like(m), m / n.clamp_min(1e-5))
        return m * valid[..., None]

    # --- public API ----------------------------------------------------------------------------
    def build_map(
        self,
        tile: Tile,
        views: ViewTensors | None,
        aerial: AerialTensor | None,
        train: bool = False,
        encode_dropped: bool = False,
    ) -> NeuralMap:
        """Neural map of ``tile`` from the modalities in config.modalities that are given. At train
        time each modality is dropped with probability config.modality_dropout (never all, and never so
        that no valid cell is left); a dropped aerial plane is not even encoded, and so is missing from the
        map's ``planes``, unless ``encode_dropped``."""
        named: dict[str, tuple[Tensor, Tensor]] = {}
        wanted = {
            "streetview": "streetview" in self.config.modalities and views is not None and len(views) > 0,
            "aerial": self.aerial is not None and aerial is not None,
        }
        given = [m for m in MODALITIES if wanted[m]]
        keep = None
        if train and len(given) > 1 and self.config.modality_dropout > 0:
            keep = dict(zip(given, (torch.rand(len(given)) >= self.config.modality_dropout).tolist()))
        if wanted["streetview"]:
            named["streetview"] = self.streetview_plane(tile, views)
        # an aerial plane that dropout removes is not encoded (unless ``encode_dropped``, or no kept plane has a
        # valid cell: then every plane is kept)
        skip = keep is not None and not keep["aerial"] and not encode_dropped and self._any_kept(named, keep)
        if wanted["aerial"] and not skip:
            named["aerial"] = self.aerial(tile, replace(aerial, image=aerial.image.to(self.device)))
        return self._fuse(tile, named, keep)

    def map_of(self, nm: NeuralMap, modalities: Sequence[str]) -> NeuralMap:
        """The map ``build_map`` gives from only ``modalities`` of the inputs ``nm`` was built from (no
        dropout), fused again from ``nm``'s planes: no encoder runs."""
        return self._fuse(nm.tile, {m: p for m, p in nm.planes.items() if m in modalities})

    @staticmethod
    def _any_kept(named: dict[str, tuple[Tensor, Tensor]], keep: dict[str, bool]) -> bool:
        return any(keep[m] and bool(p[1].any()) for m, p in named.items())

    def _fuse(
        self, tile: Tile, named: dict[str, tuple[Tensor, Tensor]], keep: dict[str, bool] | None = None
    ) -> NeuralMap:
        """Max-fuse the valid cells of the modality planes ``named`` and add the matching features. ``keep``:
        the modalities dropout keeps (train time); all are kept when no kept plane has a valid cell."""
        if not named:
            raise ValueError(f"build_map needs at least one of the modalities {self.config.modalities}")
        fused_planes = named
        if keep is not None and self._any_kept(named, keep):
            fused_planes = {m: p for m, p in named.items() if keep[m]}
        planes = list(fused_planes.values())
        feats = torch.stack([p[0].float() for p in planes])  # (M, C, rows, cols)
        valid = torch.stack([p[1] for p in planes])  # (M, rows, cols)
        fused = feats.masked_fill(~valid[:, None], -math.inf).amax(0)
        any_valid = valid.any(0)
        fused = fused.masked_fill(~any_valid[None], 0)
        matching = self.match(fused.permute(1, 2, 0), any_valid).permute(2, 0, 1)
        return NeuralMap(fused, any_valid, matching, tile, named)

    def build_query(self, view: ViewTensors, z_offset: float = 0.0) -> QueryBEV:
        """Query BEV over the frustum grid of a single view, in its gravity frame. ``z_offset``
        shifts the height planes (train-time jitter)."""
        if len(view) != 1:
            raise ValueError(f"build_query takes exactly one view, got {len(view)}")
        c = self.config
        feats, scores, cams = self.encode_views(view)
        world_T_cam = view.world_T_cam.to(torch.float64)
        grav_T_cam = (gravity_frame(world_T_cam).inverse() @ world_T_cam).to(torch.float32).to(self.device)
        points = query_grid(c.query_depth, c.query_hfov_deg, c.query_cell).to(self.device)
        f, valid = self.lifter(points, self._planes(0.0, z_offset), feats, scores, cams, grav_T_cam)
        return QueryBEV(points, f, valid, self.match(f, valid))

    # --- files ---------------------------------------------------------------------------------
    def save(self, run_dir: str | Path) -> Path:
        """Write run_dir/mapper.safetensors and run_dir/mapper.json (atomically); returns the JSON path."""
        run_dir = Path(run_dir)
        state = {k: v.detach().cpu().contiguous() for k, v in self.state_dict().items()}
        with atomic_path(run_dir / WEIGHTS) as tmp:
            save_file(state, str(tmp))
        write_text(
            run_dir / CONFIG,
            json.dumps(
                {"format": "snapseg.mapper", "version": 1, "config": self.config.to_dict()}, indent=2, sort_keys=True
            )
            + "\n",
        )
        return run_dir / CONFIG

    @staticmethod
    def read_config(path: str | Path) -> MapperConfig:
        """The MapperConfig of a run folder's mapper.json (or of that file), checked; no weights read."""
        path = Path(path)
        cfg_path = path / CONFIG if path.is_dir() else path
        if not cfg_path.is_file():
            raise InputError(cfg_path, "mapper config file does not exist")
        meta = read_json(cfg_path)
        if (
            not isinstance(meta, dict)
            or meta.get("format") != "snapseg.mapper"
            or not isinstance(meta.get("config"), dict)
        ):
            raise InputError(cfg_path, "not a snapseg mapper config (expected format 'snapseg.mapper')")
        return MapperConfig.from_dict(meta["config"], str(cfg_path))

    @classmethod
    def load(cls, path: str | Path) -> NeuralMapper:
        """Load from a run folder or its mapper.json (the weights file sits beside it)."""
        path = Path(path)
        cfg_path = path / CONFIG if path.is_dir() else path
        model = cls(cls.read_config(cfg_path), backbone_weights=False)
        weights = cfg_path.parent / WEIGHTS
        if not weights.is_file():
            raise InputError(weights, "mapper weights file does not exist")
        try:
            state = load_file(str(weights))
        except (SafetensorError, OSError) as e:
            raise InputError(weights, f"unreadable safetensors file: {e}") from None
        expected = model.state_dict()
        missing = [k for k in expected if k not in state]
        unexpected = [k for k in state if k not in expected]
        shapes = [
            f"{k} {tuple(state[k].shape)} vs {tuple(v.shape)}"
            for k, v in expected.items()
            if k in state and state[k].shape != v.shape
        ]
        if missing or unexpected or shapes:
            raise InputError(
                weights,
                f"weights do not match the config {cfg_path.name}: "
                + ", ".join(
                    f"{what} {names[:3]}"
                    for what, names in (
                        ("missing", missing),
                        ("unexpected", unexpected),
                        ("shape saved vs config", shapes),
                    )
                    if names
                ),
            )
        model.load_state_dict(state)
        return model
