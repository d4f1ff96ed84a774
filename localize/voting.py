"""Exhaustive voting baseline (OrienterNet-style) on SNAP's matching maps.

The query BEV is scattered onto a square template grid centred on the camera (template cell = map cell),
rotated into R templates (bilinear resampling; the rot90 trick computes only a quarter of them), and each
template is correlated with the map over ALL translations by FFT, summed over channels; templates are
made and correlated a chunk of rotations at a time, so memory does not grow with R. Translations whose
template overlaps too few valid map cells are masked (validity masks correlated the same way); scores are
divided by the number of valid template cells. The best (yaw, x, y) gives ``tile_T_q``.

Frames: query points in the query gravity frame (m, camera at the origin); map in the tile frame of
``tile``; the template's centre (a cell corner, since its size is even) is the camera. Unlike the pose
score E of ``snapseg.model.pose_search`` the correlation has no ReLU (it is linear, as FFT voting must be).
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from snapseg.geo.geometry import Pose2
from snapseg.geo.tiles import Tile


@dataclass
class Template:
    """Query BEV on a square grid: features (Cm, S, S), valid (S, S) bool, cell (m). Row = +y, col = +x;
    the camera sits at the grid centre (grid coords (S/2, S/2)). S is even."""

    features: Tensor
    valid: Tensor
    cell: float


def query_template(q_points: Tensor, q_matching: Tensor, q_valid: Tensor, cell: float) -> Template:
    """Splat valid query points (N, 2) gravity-frame xy with features (N, Cm) onto a square template.

    Bilinear splatting: each point spreads over the 4 template cells around it; a cell's features are the
    weighted mean of its points and it is valid if any weight reached it (points on cell centres land
    exactly in one cell). The template is large enough that any rotation about the camera stays inside.
    """
    pts, feats = q_points[q_valid].float(), q_matching[q_valid].float()
    radius = float(pts.norm(dim=-1).max()) if len(pts) else cell
    half = math.ceil(radius / cell) + 2
    size = 2 * half
    xy = pts / cell + half - 0.5  # continuous cell index (col, row), cell centres at integers
    x0 = xy.floor()
    w1 = xy - x0
    cm = feats.shape[1]
    acc = feats.new_zeros(size * size, cm)
    wsum = feats.new_zeros(size * size)
    for dx in (0, 1):
        for dy in (0, 1):
            w = (w1[:, 0] if dx else 1 - w1[:, 0]) * (w1[:, 1] if dy else 1 - w1[:, 1])
            flat = (x0[:, 1].long() + dy) * size + x0[:, 0].long() + dx
            acc.index_add_(0, flat, feats * w[:, None])
            wsum.index_add_(0, flat, w)
    valid = wsum > 1e-3
    acc = acc / wsum.clamp(min=1e-3)[:, None] * valid[:, None]
    return Template(acc.T.reshape(cm, size, size), valid.reshape(size, size), cell)


def rotate_template(t: Template, angles: Tensor) -> tuple[Tensor, Tensor]:
    """Rotate the template about the camera by each angle (radians, counter-clockwise), bilinearly.

    -> features (A, Cm, S, S) and validity (A, S, S): out(x) = in(R(-angle) x); features are divided by
    the resampled validity (normalised interpolation) and kept where it exceeds 0.5.
    """
    cm, size, _ = t.features.shape
    c, s = torch.cos(angles).float(), torch.sin(angles).float()
    # affine_grid works in normalised coords; the template is square, so R(-angle) applies unchanged
    theta = torch.stack(
        [torch.stack([c, s, torch.zeros_like(c)], -1), torch.stack([-s, c, torch.zeros_like(c)], -1)], -2
    ).to(t.features.device)
    grid = F.affine_grid(theta, [len(angles), 1, size, size], align_corners=False)
    src = torch.cat([t.features * t.valid, t.valid[None].to(t.features.dtype)])[None].expand(len(angles), -1, -1, -1)
    out = F.grid_sample(src, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
    w = out[:, -1]
    valid = w > 0.5
    feats = out[:, :-1] / w.clamp(min=1e-6)[:, None] * valid[:, None]
    return feats, valid


def rotated_chunks(t: Template, num_rotations: int, chunk: int) -> Iterator[tuple[Tensor, Tensor, Tensor]]:
    """The ``num_rotations`` templates at angles 2 pi k / R, ``chunk`` at a time (at most ``chunk``
    resampled angles live at once) -> per chunk: angle indices (k,) into that order, features
    (k, Cm, S, S), valid (k, S, S), k <= ``chunk``.

    With R divisible by 4, each chunk of the first quarter of angles is resampled once and yielded with its
    three exact rot90 copies (a square template turned by 90 degrees about its centre): indices i, i + R/4,
    i + R/2, i + 3R/4. Otherwise every angle is resampled. Every index in [0, R) is yielded exactly once.
    """
    if chunk < 1:
        raise ValueError("chunk must be >= 1")
    angles = torch.arange(num_rotations, dtype=torch.float64) * (2 * math.pi / num_rotations)
    if num_rotations % 4:
        for s in range(0, num_rotations, chunk):
            idx = torch.arange(s, min(s + chunk, num_rotations))
            yield (idx, *rotate_template(t, angles[idx]))
        return
    q = num_rotations // 4
    for s in range(0, q, chunk):
        idx = torch.arange(s, min(s + chunk, q))
        f0, v0 = rotate_template(t, angles[idx])
        # torch.rot90(k=1, dims=(row, col)) turns (x=col, y=row) clockwise; k=-1 is +90 deg counter-clockwise
        for k in range(4):
            yield idx + k * q, torch.rot90(f0, -k, dims=(-2, -1)), torch.rot90(v0, -k, dims=(-2, -1))


@dataclass
class VotingResult:
    """Best pose (tile_T_q, batch ()), its score, and the per-rotation best scores (R,)."""

    pose: Pose2
    score: float
    rotation_scores: Tensor


def fft_size(n: int) -> int:
    """Smallest 2^a 3^b 5^c >= n (fast FFT lengths)."""
    best = 1 << (n - 1).bit_length()
    p5 = 1
    while p5 < 2 * n:
        p35 = p5
        while p35 < 2 * n:
            p = p35
            while p < n:
                p *= 2
            best = min(best, p)
            p35 *= 3
        p5 *= 5
    return best


CHUNK = 8  # rotations per correlation batch: ~0.7 GB on the paper tile, as fast as 4-32 (bench_voting_memory)


def exhaustive_voting(
    q_points: Tensor,
    q_matching: Tensor,
    q_valid: Tensor,
    m_matching: Tensor,
    m_valid: Tensor,
    tile: Tile,
    num_rotations: int = 360,
    min_overlap: float = 0.3,
    chunk: int = CHUNK,
) -> VotingResult:
    """Exhaustive search over R rotations x all translations at the map cell size.

    q_points (N, 2) gravity-frame xy (m), q_matching (N, Cm), q_valid (N,); m_matching (Cm, rows, cols),
    m_valid (rows, cols) in the tile frame. A translation of a rotated template counts only if the
    template's valid cells overlap at least ``min_overlap`` x (its valid cell count) valid map cells.
    Score = sum over channels and cells of template x map / valid template cells. Translations lie on
    cell corners (the camera is at the template's centre corner).

    Templates are resampled and correlated ``chunk`` rotations at a time (``rotated_chunks``), so peak
    memory does not depend on R. With S the template size and (ph, pw) the FFT size (>= rows + S - 1,
    cols + S - 1) it is about
    - per chunk: chunk x Cm x ph x pw x 12 bytes (the zero-padded templates in float32, their spectra and
      the map x template products in complex64, ph x (pw // 2 + 1) each) + a few copies of the resampled
      templates chunk x (Cm + 1) x S x S float32 + the correlation and overlap surfaces (chunk x ph x pw);
    - fixed: the map spectra (Cm + 1) x ph x (pw // 2 + 1) complex64, the template, R scores and indices.
    The paper's tile (80 x 320 cells) with SNAP's 16 m query (S = 202, ph x pw = 288 x 540) and Cm = 32
    needs ~75 MB per rotation of the chunk: 0.68 GB above the process at chunk 8, at 360 or 1440 rotations
    (bench/bench_voting_memory.py; the former all-at-once templates took 4.3 GB at 360, ~17 GB at 1440).
    ``chunk`` changes the scores only through the batched FFT's float rounding (~1e-7 relative).
    """
    with torch.no_grad():
        t = query_template(q_points, q_matching, q_valid, tile.cell)
        rows, cols = m_valid.shape
        size = t.valid.shape[0]
        ph, pw = fft_size(rows + size - 1), fft_size(cols + size - 1)
        m_feat = (m_matching.float() * m_valid).to(t.features.device)
        fm = torch.fft.rfft2(m_feat, s=(ph, pw))  # (Cm, ph, pw//2+1)
        fmv = torch.fft.rfft2(m_valid.float(), s=(ph, pw))
        # shift (di, dj) in [-(size-1), rows-1] x [-(size-1), cols-1] lives at index (di mod ph, dj mod pw)
        di = torch.arange(-(size - 1), rows)
        dj = torch.arange(-(size - 1), cols)
        ii, jj = di % ph, dj % pw
        best_score = torch.full((num_rotations,), -math.inf)
        best_idx = torch.zeros(num_rotations, dtype=torch.long)
        for r_idx, f, v in rotated_chunks(t, num_rotations, chunk):
            v = v.float()
            ft = torch.fft.rfft2(f, s=(ph, pw))  # (k, Cm, ph, pw//2+1)
            corr = torch.fft.irfft2((fm[None] * ft.conj()).sum(1), s=(ph, pw))[:, ii][:, :, jj]
            overlap = torch.fft.irfft2(fmv[None] * torch.fft.rfft2(v, s=(ph, pw)).conj(), s=(ph, pw))[:, ii][:, :, jj]
            n_valid = v.sum((-2, -1)).clamp(min=1)[:, None, None]
            score = (corr / n_valid).masked_fill(overlap < min_overlap * n_valid - 0.5, -math.inf)
            best_score[r_idx], best_idx[r_idx] = score.flatten(1).max(1)
        r = int(best_score.argmax())
        i, j = divmod(int(best_idx[r]), len(dj))
        uv = torch.tensor([size / 2 + float(dj[j]), size / 2 + float(di[i])], dtype=torch.float64)
        angle = torch.tensor(r * (2 * math.pi / num_rotations), dtype=torch.float64)  # = rotated_chunks' angle r
        pose = Pose2(angle.float(), tile.grid_to_tile(uv).float())
        return VotingResult(pose, float(best_score[r]), best_score)
