import pytest
import torch

from sbp_rl.modules.points.attention_pool import AttentionPool


def _set(seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(3, 7, 8, generator=g)
    mask = torch.arange(7).expand(3, 7) < torch.tensor([[7], [3], [0]])
    return x, mask


def test_shapes_and_weights():
    pool = AttentionPool(8, num_heads=2, out_dim=6)
    x, mask = _set()
    token, weights = pool(x, mask, need_weights=True)
    assert token.shape == (3, 6) and weights.shape == (3, 2, 7)
    torch.testing.assert_close(weights[:2].sum(-1), torch.ones(2, 2))
    assert weights[~mask.unsqueeze(1).expand_as(weights)].abs().sum() == 0
    assert pool.get_out_dim() == 6
    torch.testing.assert_close(pool(x, mask), token)


def test_empty_set_gives_zero_token_and_finite_grads():
    pool = AttentionPool(8, num_heads=4)
    x, mask = _set()
    x.requires_grad_(True)
    token = pool(x, mask)
    assert token[2].abs().sum() == 0
    token.sum().backward()
    assert all(torch.isfinite(p.grad).all() for p in pool.parameters())
    assert torch.isfinite(x.grad).all() and x.grad[2].abs().sum() == 0


def test_padding_and_order_invariance():
    pool = AttentionPool(8, num_heads=2)
    x, mask = _set()
    ref = pool(x, mask)
    junk = x.clone()
    junk[~mask] = float("nan")
    torch.testing.assert_close(pool(junk, mask), ref)
    torch.testing.assert_close(pool(x[1:2, :3], mask[1:2, :3]), ref[1:2])
    perm = torch.randperm(7, generator=torch.Generator().manual_seed(3))
    torch.testing.assert_close(pool(x[:, perm], mask[:, perm]), ref)


def test_bad_arguments_raise():
    with pytest.raises(ValueError, match="multiple of num_heads"):
        AttentionPool(10, num_heads=4)
    pool = AttentionPool(8)
    x, mask = _set()
    with pytest.raises(ValueError, match="bool mask"):
        pool(x, mask.float())
    with pytest.raises(ValueError, match=r"\[..., N, 8\]"):
        pool(x[..., :4], mask)
