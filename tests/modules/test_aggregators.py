import pytest
import torch

from sbp_rl.modules.points.pointnet import PointNetAggregator, PointSet, check_point_set


def _points(batch=3, m=12, c=5, seed=0):
    g = torch.Generator().manual_seed(seed)
    coords = torch.randn(batch, m, 3, generator=g)
    feats = torch.randn(batch, m, c, generator=g)
    counts = torch.tensor([m, m // 2, 1][:batch]).unsqueeze(-1)
    mask = torch.arange(m).expand(batch, m) < counts
    return coords, feats, mask


def test_shapes_and_masked_outputs_are_zero():
    agg = PointNetAggregator(5, out_dim=16, hidden_dims=(8, 8))
    coords, feats, mask = _points()
    out = agg(coords, feats, mask)
    assert isinstance(out, PointSet)
    assert out.features.shape == (3, 12, 16) and agg.get_out_dim() == 16
    assert out.mask is mask
    assert out.features[~mask].abs().sum() == 0
    assert out.features[mask].abs().sum() > 0


def test_extra_leading_dims():
    agg = PointNetAggregator(5, out_dim=4)
    coords, feats, mask = _points()
    out = agg(coords.expand(2, -1, -1, -1), feats.expand(2, -1, -1, -1), mask.expand(2, -1, -1))
    assert out.features.shape == (2, 3, 12, 4)
    torch.testing.assert_close(out.features[1], agg(coords, feats, mask).features)


def test_padded_points_never_change_valid_outputs():
    agg = PointNetAggregator(5, out_dim=8)
    coords, feats, mask = _points()
    ref = agg(coords, feats, mask).features
    junk_c, junk_f = coords.clone(), feats.clone()
    junk_c[~mask], junk_f[~mask] = 1e6, float("nan")
    out = agg(junk_c, junk_f, mask).features
    torch.testing.assert_close(out, ref)
    assert torch.isfinite(out).all()


def test_point_order_equivariance():
    agg = PointNetAggregator(5, out_dim=8)
    coords, feats, mask = _points()
    perm = torch.randperm(12, generator=torch.Generator().manual_seed(1))
    ref = agg(coords, feats, mask).features
    out = agg(coords[:, perm], feats[:, perm], mask[:, perm]).features
    torch.testing.assert_close(out, ref[:, perm])


def test_bad_shapes_raise():
    agg = PointNetAggregator(5)
    coords, feats, mask = _points()
    with pytest.raises(ValueError, match="features"):
        agg(coords, feats[..., :4], mask)
    with pytest.raises(ValueError, match="coords"):
        agg(coords[..., :2], feats, mask)
    with pytest.raises(ValueError, match="bool"):
        agg(coords, feats, mask.float())
    with pytest.raises(ValueError, match="mask"):
        check_point_set(coords, feats, mask[:, :3], 5)
