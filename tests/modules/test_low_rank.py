"""LowRankFeatures: decoded embeddings held in their basis, and the point network that folds it."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from sbp_rl.modules.points.attention_pool import AttentionPool
from sbp_rl.modules.points.low_rank import LowRankFeatures
from sbp_rl.modules.points.point_transformer import PointTransformerAggregator
from sbp_rl.modules.points.pointnet import PointNetAggregator
from sbp_rl.modules.policy.map_token import MapTokenEncoder


def decoded(hidden: int = 5, k: int = 24, shape=(3, 40)) -> torch.Tensor:
    torch.manual_seed(0)
    decoder = nn.Sequential(
        nn.Linear(4, hidden), nn.LayerNorm(hidden), nn.ReLU(), nn.Linear(hidden, k)
    )
    with torch.no_grad():
        return decoder(torch.randn(*shape, 4))


def test_fit_finds_the_decoders_subspace_and_reconstructs_it():
    features = decoded(hidden=5)
    mask = torch.rand(3, 40) < 0.8
    low = LowRankFeatures.fit(features, mask)
    assert low.rank <= 5 and low.shape == features.shape
    torch.testing.assert_close(low.dense()[mask], features[mask], rtol=1e-5, atol=1e-5)
    assert low.coeff[~mask].eq(0).all()  # padded rows read as the mean only
    torch.testing.assert_close(low.basis @ low.basis.T, torch.eye(low.rank), atol=1e-5, rtol=0)
    full = torch.randn(2, 30, 8)  # full rank: every direction kept
    assert LowRankFeatures.fit(full, torch.ones(2, 30, dtype=torch.bool)).rank == 8


def test_linear_and_indexing_match_the_dense_features():
    features = decoded()
    low = LowRankFeatures.fit(features, torch.ones(3, 40, dtype=torch.bool))
    weight, bias = torch.randn(7, 24), torch.randn(7)
    ref = nn.functional.linear(features, weight, bias)
    torch.testing.assert_close(low.linear(weight, bias), ref, rtol=1e-4, atol=1e-4)
    rows = torch.tensor([2, 0, 2])
    torch.testing.assert_close(low[rows].dense(), features[rows], rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize(
    "make",
    [
        lambda: PointNetAggregator(24, out_dim=8, hidden_dims=(16,)),
        lambda: PointNetAggregator(24, out_dim=8, hidden_dims=()),
        lambda: PointTransformerAggregator(24, dims=(8, 16), num_samples=(20, 6), num_neighbors=4),
    ],
    ids=["pointnet", "pointnet-no-hidden", "point-transformer"],
)
def test_aggregators_fold_the_basis_into_their_first_layer(make):
    """Same output and the same gradients as the dense features."""
    features = decoded()
    mask = torch.rand(3, 40) < 0.8
    coords = torch.rand(3, 40, 3)
    low = LowRankFeatures.fit(features, mask)
    assert make().accepts_low_rank
    torch.manual_seed(1)
    agg = make()
    ref = agg(coords, features, mask).features
    ref_grads = torch.autograd.grad(ref.square().sum(), list(agg.parameters()))
    out = agg(coords, low, mask).features
    grads = torch.autograd.grad(out.square().sum(), list(agg.parameters()))
    torch.testing.assert_close(out, ref, rtol=1e-4, atol=1e-4)
    for g, r in zip(grads, ref_grads, strict=True):
        torch.testing.assert_close(g, r, rtol=1e-3, atol=1e-3)


def test_token_encoders_take_low_rank_features_with_any_aggregator():
    features = decoded(k=8)
    mask = torch.ones(3, 40, dtype=torch.bool)
    coords = torch.rand(3, 40, 3)
    low = LowRankFeatures.fit(features, mask)
    torch.manual_seed(0)
    transformer = PointTransformerAggregator(8, dims=(8,), num_samples=(20,), num_neighbors=4)
    enc = MapTokenEncoder(nn.Linear(4, 8), transformer, AttentionPool(8, out_dim=6))
    torch.testing.assert_close(
        enc.encode_features(low, coords, mask),
        enc.encode_features(features, coords, mask),
        rtol=1e-4,
        atol=1e-4,
    )


def test_fit_rejects_a_mask_of_the_wrong_shape():
    with pytest.raises(ValueError, match=r"mask must be bool of shape \[3, 40\]"):
        LowRankFeatures.fit(decoded(), torch.ones(3, 41, dtype=torch.bool))
