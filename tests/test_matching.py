"""Dual softmax, masking, dustbin gradient and fixed-shape sampling without replacement."""

import torch

from geosem.matching import dual_softmax, gumbel_topk, match_scores, sample_correspondences


def test_match_scores_is_scaled_dot_product():
    ds, dg = torch.randn(2, 4, 3), torch.randn(2, 4, 5)
    ref = torch.einsum("bds,bdg->bsg", ds, dg) / 0.1
    assert torch.allclose(match_scores(ds, dg, 0.1), ref, atol=1e-5)


def test_dual_softmax_rows_cols_and_dustbin():
    logits = torch.randn(1, 3, 4)
    db = torch.tensor(1.0)
    P = dual_softmax(logits, torch.ones(1, 3, dtype=torch.bool), torch.ones(1, 4, dtype=torch.bool), db)
    aug = torch.full((1, 4, 5), 1.0)
    aug[:, :3, :4] = logits
    ref = (aug.softmax(2) * aug.softmax(1))[:, :3, :4]
    assert torch.allclose(P, ref, atol=1e-6)
    assert (P.sum(2) <= 1 + 1e-6).all() and (P.sum(1) <= 1 + 1e-6).all()


def test_dual_softmax_masks_invalid_cells_and_stays_finite():
    logits = torch.randn(2, 3, 4)
    vs = torch.tensor([[True, False, True], [False, False, False]])
    vg = torch.tensor([[True, True, False, True], [True, True, True, True]])
    P = dual_softmax(logits, vs, vg, torch.tensor(0.5))
    assert torch.isfinite(P).all()
    assert (P[0, 1] == 0).all() and (P[0, :, 2] == 0).all() and (P[1] == 0).all()
    assert (P[0, 0, 0] > 0) and (P[0, 2, 3] > 0)


def test_dustbin_receives_gradient():
    db = torch.tensor(1.0, requires_grad=True)
    logits = torch.randn(2, 5, 6, requires_grad=True)
    P = dual_softmax(logits, torch.ones(2, 5, dtype=torch.bool), torch.ones(2, 6, dtype=torch.bool), db)
    (P * torch.randn_like(P)).sum().backward()
    assert db.grad is not None and torch.isfinite(db.grad) and db.grad.abs() > 0
    assert torch.isfinite(logits.grad).all()


def test_sampling_without_replacement_never_draws_zero_probability():
    P = torch.zeros(2, 4, 5)
    P[0, 1, 2], P[0, 3, 4], P[0, 0, 0] = 0.5, 0.2, 0.1  # 3 non-zero entries, draw 6
    P[1] = torch.rand(4, 5) + 0.01
    g = torch.Generator().manual_seed(0)
    idx_s, idx_g, w = sample_correspondences(P, num=6, generator=g)
    assert idx_s.shape == (2, 6) and w.shape == (2, 6)
    flat = idx_s * 5 + idx_g
    for b in range(2):
        assert len(set(flat[b].tolist())) == 6  # without replacement
    assert torch.equal(w, P.reshape(2, -1).gather(1, flat))
    live = {(int(s), int(t)) for s, t, x in zip(idx_s[0], idx_g[0], w[0]) if x > 0}
    assert live == {(1, 2), (3, 4), (0, 0)}  # all positive entries come first, zeros weigh 0
    assert (w[0] > 0).sum() == 3 and (w[1] > 0).all()


def test_sampling_weights_carry_gradient_to_P():
    P = torch.rand(1, 3, 3, requires_grad=True)
    _, _, w = sample_correspondences(P, num=4)
    w.sum().backward()
    assert (P.grad > 0).sum() == 4


def test_gumbel_topk_frequencies_follow_probabilities():
    p = torch.tensor([[0.7, 0.2, 0.1, 0.0]]).expand(4000, -1)
    first = gumbel_topk(p.contiguous(), 1, torch.Generator().manual_seed(1))[:, 0]
    freq = torch.bincount(first, minlength=4).float() / 4000
    assert torch.allclose(freq, torch.tensor([0.7, 0.2, 0.1, 0.0]), atol=0.03)
