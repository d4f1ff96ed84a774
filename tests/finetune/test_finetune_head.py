"""The semantic head, its masked/weighted losses, the official class weights and the flips."""

import pytest
import torch
import torch.nn.functional as F

from finetune.head import (
    ClassWeights,
    HeadConfig,
    SemanticHead,
    flip_maps,
    label_frequencies,
    random_flips,
    semantic_losses,
)

N = 255


def test_head_shapes_and_invalid_cells_zero():
    torch.manual_seed(0)
    head = SemanticHead(HeadConfig(in_dim=6, hidden=16))
    f = torch.randn(2, 6, 8, 12)
    v = torch.rand(2, 8, 12) > 0.3
    s, o = head(f, v)
    assert s.shape == (2, 5, 8, 12) and o.shape == (2, 5, 8, 12)
    assert (s[~v.unsqueeze(1).expand_as(s)] == 0).all() and (o.permute(0, 2, 3, 1)[~v] == 0).all()
    # invalid inputs are masked: changing features there leaves valid outputs untouched
    f2 = f.clone()
    f2.permute(0, 2, 3, 1)[~v] = 1e3
    s2, _ = head(f2, v)
    assert torch.allclose(s, s2)


def test_losses_by_hand_and_ignored_cells():
    torch.manual_seed(1)
    s_logits, o_logits = torch.randn(1, 5, 2, 3), torch.randn(1, 5, 2, 3)
    surface = torch.tensor([[[0, 4, N], [2, N, 1]]])
    objects = (torch.rand(1, 5, 2, 3) > 0.5).float()
    mask = torch.tensor([[[True, True, False], [True, True, True]]])
    w = ClassWeights(torch.tensor([1.0, 2, 3, 4, 5]), torch.full((5,), 3.0), torch.full((5,), 0.5))
    out = semantic_losses(s_logits, o_logits, surface, objects, mask, w)
    # surface: weighted CE averaged over the 4 labelled cells (count, not weight sum)
    terms = []
    for r, c in [(0, 0), (0, 1), (1, 0), (1, 2)]:
        lab = int(surface[0, r, c])
        terms.append(w.surface[lab] * -F.log_softmax(s_logits[0, :, r, c], 0)[lab])
    assert out["surface"].item() == pytest.approx(sum(terms).item() / 4, rel=1e-5)
    # objects: mean over classes of weighted BCE, averaged over the 5 masked cells
    tot = 0.0
    for r in range(2):
        for c in range(3):
            if not mask[0, r, c]:
                continue
            x, y = o_logits[0, :, r, c], objects[0, :, r, c]
            bce = -(y * F.logsigmoid(x) + (1 - y) * F.logsigmoid(-x))
            tot += (bce * torch.where(y > 0.5, 3.0, 0.5)).mean().item()
    assert out["objects"].item() == pytest.approx(tot / 5, rel=1e-5)
    assert out["total"].item() == pytest.approx((out["surface"].item() + out["objects"].item()) / 2)
    # ignored cells do not matter
    s2, o2 = s_logits.clone(), o_logits.clone()
    s2[0, :, 0, 2] = 100.0
    s2[0, :, 1, 1] = -50.0
    o2[0, :, 0, 2] = 100.0
    out2 = semantic_losses(s2, o2, surface, objects, mask, w)
    assert torch.allclose(out2["total"], out["total"])


def test_empty_masks_give_zero_loss_with_grad():
    s = torch.randn(1, 5, 2, 2, requires_grad=True)
    o = torch.randn(1, 5, 2, 2, requires_grad=True)
    out = semantic_losses(
        s, o, torch.full((1, 2, 2), N), torch.zeros(1, 5, 2, 2), torch.zeros(1, 2, 2, dtype=torch.bool)
    )
    assert out["total"].item() == 0.0
    out["total"].backward()
    assert s.grad is not None and (s.grad == 0).all()


def test_official_balancing_weights():
    """Numbers quoted from the official SNAP code (reference section 6.4)."""
    areas = torch.tensor([0.036434, 0.226553, 0.446990, 0.085374, 0.204649])
    indep = torch.tensor([0.000960, 0.000559, 0.000738])
    w = ClassWeights.from_frequencies(areas, indep)
    assert w.surface.tolist() == pytest.approx([5.489, 0.883, 0.447, 2.343, 0.977], abs=1e-3)
    assert w.object_pos.tolist() == pytest.approx([333.33] * 3, abs=0.01)
    assert w.object_neg.tolist() == pytest.approx([0.3337] * 3, abs=1e-4)
    # multi-class renormalises: scaled frequencies give the same weights
    assert torch.allclose(ClassWeights.from_frequencies(areas * 3, indep).surface, w.surface)


def test_label_frequencies():
    surface = torch.tensor([0, 0, 1, N, 4, 4, 4, 4])
    objects = torch.zeros(8, 5)
    objects[0, 1] = objects[3, 1] = objects[7, 4] = 1
    mask = torch.tensor([True] * 6 + [False] * 2)
    sf, of = label_frequencies(surface, objects, mask)
    assert sf.tolist() == pytest.approx([2 / 7, 1 / 7, 0, 0, 4 / 7])
    assert of.tolist() == pytest.approx([0, 2 / 6, 0, 0, 0])


def test_flips_keep_labels_aligned():
    g = torch.Generator().manual_seed(3)
    B, R, W = 6, 4, 7
    surface = torch.randint(0, 5, (B, R, W))
    features = F.one_hot(surface, 5).permute(0, 3, 1, 2).float() + 0.01 * torch.arange(W).float()
    valid = torch.rand(B, R, W, generator=g) > 0.2
    objects = (torch.rand(B, 5, R, W, generator=g) > 0.5).float()
    fx, fy = random_flips(B, g)
    fx[0], fy[0], fx[1], fy[1] = True, False, False, True  # make sure both axes occur
    out = flip_maps({"features": features, "valid": valid, "surface": surface, "objects": objects}, fx, fy)
    assert torch.equal(out["features"][:, :5].argmax(1), out["surface"])
    assert torch.equal(out["surface"][0], surface[0].flip(-1)) and torch.equal(out["valid"][1], valid[1].flip(-2))
    assert torch.equal(out["objects"][0], objects[0].flip(-1))
    for b in range(B):
        dims = [d for d, f in ((-1, fx[b]), (-2, fy[b])) if f]
        assert torch.equal(out["objects"][b], objects[b].flip(dims) if dims else objects[b])
    back = flip_maps(out, fx, fy)
    for k in ("features", "valid", "surface", "objects"):
        assert torch.equal(back[k], {"features": features, "valid": valid, "surface": surface, "objects": objects}[k])


FREQ_S = torch.tensor([0.5, 0.3, 0.04, 0.1, 0.06])
FREQ_O = torch.tensor([0.02, 0.004, 0.003, 0.002, 0.0005])


@pytest.mark.parametrize("scheme", ["sqrt", "capped"])
def test_normalised_schemes_average_one_and_keep_their_ratio(scheme):
    w = ClassWeights.from_frequencies(FREQ_S, FREQ_O, scheme)
    fo = FREQ_O.clamp_min(1e-3).double()
    assert (FREQ_S.double() * w.surface.double()).sum().item() == pytest.approx(1.0, rel=1e-5)
    mean = fo * w.object_pos.double() + (1 - fo) * w.object_neg.double()
    assert mean.tolist() == pytest.approx([1.0] * 5, rel=1e-5)
    ratio = (w.object_pos / w.object_neg).double()
    want = ((1 - fo) / fo).sqrt() if scheme == "sqrt" else ((1 - fo) / fo).clamp_max(10)
    assert ratio.tolist() == pytest.approx(want.tolist(), rel=1e-5)
    if scheme == "sqrt":  # w_c ~ 1 / sqrt(f_c)
        assert (w.surface * FREQ_S.sqrt()).tolist() == pytest.approx([float(w.surface[0] * FREQ_S[0].sqrt())] * 5)
    else:
        paper = ClassWeights.from_frequencies(FREQ_S, FREQ_O, "paper").surface
        assert w.surface.tolist() == pytest.approx(paper.clamp_max(10).tolist())
    assert w.focal_gamma == 0 and w.scheme == scheme


def test_posweight_focal_none_and_round_trip():
    w = ClassWeights.from_frequencies(FREQ_S, FREQ_O, "posweight")
    fo = FREQ_O.clamp_min(1e-3)
    assert w.object_neg.tolist() == [1.0] * 5 and w.object_pos.tolist() == pytest.approx(((1 - fo) / fo).tolist())
    f = ClassWeights.from_frequencies(FREQ_S, FREQ_O, "focal")
    assert f.focal_gamma == 2.0 and f.surface.tolist() == [1.0] * 5 and f.object_pos.tolist() == [1.0] * 5
    assert ClassWeights.from_frequencies(FREQ_S, FREQ_O, "none").focal_gamma == 0
    back = ClassWeights.from_json(f.to_dict())
    assert back.focal_gamma == 2.0 and back.scheme == "focal" and torch.equal(back.surface, f.surface)
    with pytest.raises(ValueError, match="class weights must be one of"):
        ClassWeights.from_frequencies(FREQ_S, FREQ_O, "inverse")


def test_focal_loss_by_hand():
    torch.manual_seed(2)
    s_logits, o_logits = torch.randn(1, 5, 2, 2), torch.randn(1, 5, 2, 2)
    surface = torch.tensor([[[0, 3], [N, 1]]])
    objects = (torch.rand(1, 5, 2, 2) > 0.5).float()
    mask = torch.ones(1, 2, 2, dtype=torch.bool)
    w = ClassWeights.from_frequencies(FREQ_S, FREQ_O, "focal")
    out = semantic_losses(s_logits, o_logits, surface, objects, mask, w)
    terms = []
    for r, c in [(0, 0), (0, 1), (1, 1)]:
        p = F.softmax(s_logits[0, :, r, c], 0)[surface[0, r, c]]
        terms.append(-((1 - p) ** 2) * torch.log(p))
    assert out["surface"].item() == pytest.approx(sum(terms).item() / 3, rel=1e-5)
    p = torch.sigmoid(o_logits)
    pt = torch.where(objects > 0.5, p, 1 - p)
    assert out["objects"].item() == pytest.approx((-((1 - pt) ** 2) * torch.log(pt)).mean().item(), rel=1e-5)
    # gamma 0 is the plain (unweighted) loss
    plain = semantic_losses(s_logits, o_logits, surface, objects, mask, ClassWeights.uniform())
    assert plain["total"] > out["total"]
