"""The all-at-once FFT voting of localize.voting before its templates were streamed: the reference of
tests/localize/test_voting.py and the "before" of bench/bench_voting_memory.py; and ``rotated_templates``, the
streamed ``rotated_chunks`` gathered at once for the tests."""

from __future__ import annotations

import math

import torch
from torch import Tensor

from localize.voting import Template, VotingResult, fft_size, query_template, rotate_template, rotated_chunks
from snapseg.geo.geometry import Pose2
from snapseg.geo.tiles import Tile


def rotated_templates(t: Template, num_rotations: int) -> tuple[Tensor, Tensor, Tensor]:
    """All ``num_rotations`` templates at once (memory R x Cm x S x S; for inspection and tests,
    ``exhaustive_voting`` streams ``rotated_chunks``) -> angles (R,) = 2 pi k / R, features (R, Cm, S, S),
    valid (R, S, S)."""
    angles = torch.arange(num_rotations, dtype=torch.float64) * (2 * math.pi / num_rotations)
    cm, size, _ = t.features.shape
    feats = t.features.new_empty(num_rotations, cm, size, size)
    valid = torch.empty(num_rotations, size, size, dtype=torch.bool, device=t.features.device)
    for idx, f, v in rotated_chunks(t, num_rotations, num_rotations):
        feats[idx], valid[idx] = f, v
    return angles, feats, valid


def templates_all_at_once(t: Template, num_rotations: int) -> tuple[Tensor, Tensor, Tensor]:
    """The former ``rotated_templates``: every template materialised, (R,), (R, Cm, S, S), (R, S, S)."""
    angles = torch.arange(num_rotations, dtype=torch.float64) * (2 * math.pi / num_rotations)
    if num_rotations % 4:
        return (angles, *rotate_template(t, angles))
    f0, v0 = rotate_template(t, angles[: num_rotations // 4])
    feats = torch.cat([torch.rot90(f0, -k, dims=(-2, -1)) for k in range(4)])
    valid = torch.cat([torch.rot90(v0, -k, dims=(-2, -1)) for k in range(4)])
    return angles, feats, valid


def voting_all_at_once(
    q_points: Tensor,
    q_matching: Tensor,
    q_valid: Tensor,
    m_matching: Tensor,
    m_valid: Tensor,
    tile: Tile,
    num_rotations: int,
    min_overlap: float = 0.3,
    chunk: int = 8,
) -> VotingResult:
    """The former ``exhaustive_voting``, kept as the reference (also the "before" of
    bench/bench_voting_memory.py): all R templates first (R x Cm x S x S), then correlated ``chunk`` at a
    time in the angle order."""
    t = query_template(q_points, q_matching, q_valid, tile.cell)
    angles, feats, valid = templates_all_at_once(t, num_rotations)
    rows, cols = m_valid.shape
    size = t.valid.shape[0]
    ph, pw = fft_size(rows + size - 1), fft_size(cols + size - 1)
    fm = torch.fft.rfft2(m_matching.float() * m_valid, s=(ph, pw))
    fmv = torch.fft.rfft2(m_valid.float(), s=(ph, pw))
    di, dj = torch.arange(-(size - 1), rows), torch.arange(-(size - 1), cols)
    ii, jj = di % ph, dj % pw
    best_score = torch.full((num_rotations,), -math.inf)
    best_idx = torch.zeros(num_rotations, dtype=torch.long)
    for s in range(0, num_rotations, chunk):
        f, v = feats[s : s + chunk], valid[s : s + chunk].float()
        ft = torch.fft.rfft2(f, s=(ph, pw))
        corr = torch.fft.irfft2((fm[None] * ft.conj()).sum(1), s=(ph, pw))[:, ii][:, :, jj]
        overlap = torch.fft.irfft2(fmv[None] * torch.fft.rfft2(v, s=(ph, pw)).conj(), s=(ph, pw))[:, ii][:, :, jj]
        n_valid = v.sum((-2, -1)).clamp(min=1)[:, None, None]
        score = (corr / n_valid).masked_fill(overlap < min_overlap * n_valid - 0.5, -math.inf)
        best_score[s : s + chunk], best_idx[s : s + chunk] = score.flatten(1).max(1)
    r = int(best_score.argmax())
    i, j = divmod(int(best_idx[r]), len(dj))
    uv = torch.tensor([size / 2 + float(dj[j]), size / 2 + float(di[i])], dtype=torch.float64)
    pose = Pose2(angles[r].float(), tile.grid_to_tile(uv).float())
    return VotingResult(pose, float(best_score[r]), best_score)
