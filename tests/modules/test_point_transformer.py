import pytest
import torch

from sbp_rl.modules.points.attention_pool import AttentionPool
from sbp_rl.modules.points.point_transformer import (
    PointTransformerAggregator,
    TransitionDown,
    farthest_point_sample,
    gather_points,
    knn_query,
)


def _points(batch=3, m=40, c=6, counts=(40, 17, 3), seed=0):
    g = torch.Generator().manual_seed(seed)
    coords = torch.randn(batch, m, 3, generator=g)
    feats = torch.randn(batch, m, c, generator=g)
    mask = torch.arange(m).expand(batch, m) < torch.tensor(counts).unsqueeze(-1)
    return coords, feats, mask


def _reference_fps(coords, valid, s):
    """Plain loop FPS over the valid points of one row, same start rule."""
    pts = coords[valid]
    ids = valid.nonzero().squeeze(-1)
    centroid = pts.mean(0)
    chosen = [int(((pts - centroid) ** 2).sum(-1).argmax())]
    while len(chosen) < min(s, len(pts)):
        d = torch.stack([((pts - pts[c]) ** 2).sum(-1) for c in chosen]).amin(0)
        chosen.append(int(d.argmax()))
    return ids[chosen].tolist()


def test_fps_matches_reference_and_never_picks_padding():
    coords, _, mask = _points()
    idx, valid = farthest_point_sample(coords, mask, 8)
    assert idx.shape == valid.shape == (3, 8)
    assert valid.sum(-1).tolist() == [8, 8, 3]
    for b in range(3):
        picked = idx[b][valid[b]].tolist()
        assert picked == _reference_fps(coords[b], mask[b], 8)
        assert all(mask[b, i] for i in idx[b].tolist())  # even repeats are real points
        assert len(set(picked)) == len(picked)


def test_fps_all_padding_row():
    coords, _, mask = _points()
    mask[1] = False
    _, valid = farthest_point_sample(coords, mask, 4)
    assert not valid[1].any() and valid[0].all()


def test_knn_matches_brute_force_and_respects_mask_and_radius():
    coords, _, mask = _points()
    query = coords[:, :10]
    idx, valid = knn_query(query, coords, mask, k=5, chunk_elements=64)
    d = torch.cdist(query, coords).masked_fill(~mask[:, None], float("inf"))
    ref = d.topk(5, largest=False).indices
    torch.testing.assert_close(idx[valid], ref[valid])
    assert valid[0].all() and valid[1].all() and valid[2].sum(-1).eq(3).all()
    assert mask.gather(1, idx.flatten(1))[valid.flatten(1)].all()
    _, vr = knn_query(query, coords, mask, k=5, radius=0.5)
    assert (vr <= valid).all()
    assert torch.equal(vr, valid & (d.gather(-1, idx) <= 0.5))


def test_gather_points():
    x = torch.randn(2, 5, 3)
    idx = torch.randint(5, (2, 4, 2))
    out = gather_points(x, idx)
    torch.testing.assert_close(out[1, 2, 1], x[1, idx[1, 2, 1]])


def _aggregator(**kw):
    torch.manual_seed(0)
    kw = {"dims": (8, 16), "num_samples": (16, 6), "num_neighbors": 4, **kw}
    return PointTransformerAggregator(6, **kw)


def test_shapes_and_masks():
    agg = _aggregator()
    coords, feats, mask = _points()
    out = agg(coords, feats, mask)
    assert out.coords.shape == (3, 6, 3) and out.features.shape == (3, 6, 16)
    assert out.mask.sum(-1).tolist() == [6, 6, 3]
    assert out.features[~out.mask].abs().sum() == 0
    assert agg.get_out_dim() == 16
    lead = agg(coords.expand(2, -1, -1, -1), feats.expand(2, -1, -1, -1), mask.expand(2, -1, -1))
    assert lead.features.shape == (2, 3, 6, 16)


@pytest.mark.parametrize("radius", [None, 1.0])
def test_padding_never_changes_valid_outputs(radius):
    agg = _aggregator(radius=radius)
    coords, feats, mask = _points()
    ref = agg(coords, feats, mask)
    junk_c, junk_f = coords.clone(), feats.clone()
    junk_c[~mask], junk_f[~mask] = 0.0, float("nan")  # padding at the origin and NaN features
    out = agg(junk_c, junk_f, mask)
    torch.testing.assert_close(out.features, ref.features)
    # The same set with less padding gives the same result.
    short = agg(coords[1:2, :17], feats[1:2, :17], mask[1:2, :17])
    torch.testing.assert_close(short.features, ref.features[1:2])


def test_pooled_token_invariant_to_point_order():
    agg, pool = _aggregator(), AttentionPool(16, num_heads=2)
    coords, feats, mask = _points()
    ref = pool(*agg(coords, feats, mask)[1:])
    perm = torch.randperm(40, generator=torch.Generator().manual_seed(5))
    out = pool(*agg(coords[:, perm], feats[:, perm], mask[:, perm])[1:])
    torch.testing.assert_close(out, ref)


def test_small_sets_skip_sampling_and_chunking_is_exact():
    coords, feats, mask = _points(m=10, counts=(10, 4, 0))
    agg = _aggregator()  # num_samples 16 > 10: keeps all points in stage 1
    out = agg(coords, feats, mask)
    assert out.mask.sum(-1).tolist() == [6, 4, 0]
    assert torch.isfinite(out.features).all() and out.features[2].abs().sum() == 0
    big = _aggregator(chunk_elements=1 << 20)
    tiny = _aggregator(chunk_elements=8)
    torch.testing.assert_close(
        tiny(coords, feats, mask).features, big(coords, feats, mask).features
    )


def test_gradients_reach_parameters():
    agg, pool = _aggregator(), AttentionPool(16, num_heads=2)
    coords, feats, mask = _points()
    feats.requires_grad_(True)
    pool(*agg(coords, feats, mask)[1:]).square().sum().backward()
    grads = [p.grad for p in agg.parameters()]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)
    assert feats.grad[~mask].abs().sum() == 0


def test_bad_config_raises():
    with pytest.raises(ValueError, match="equal length"):
        PointTransformerAggregator(6, dims=(8, 16), num_samples=(4,))
    with pytest.raises(ValueError, match="one value per stage"):
        PointTransformerAggregator(6, dims=(8, 16), num_samples=(8, 4), radius=[0.1])


def test_transition_down_projection_order_is_exact():
    torch.manual_seed(0)
    coords, feats, mask = _points(m=40)
    few = TransitionDown(6, 8, num_samples=3, num_neighbors=4)  # 12 pairs < 40 points
    many = TransitionDown(6, 8, num_samples=30, num_neighbors=4)  # 120 pairs > 40 points
    many.load_state_dict(few.state_dict())
    out_few, out_many = few(coords, feats, mask), many(coords, feats, mask)
    # The 3 FPS centres are the first 3 of the 30: same neighbourhoods, same features.
    torch.testing.assert_close(out_few.features, out_many.features[:, :3])


def test_float64_points_keep_their_precision():
    # 1e-10 apart: equal in float32, ordered in float64
    pts = torch.tensor([[[-(1.0 + 1e-10), 0, 0], [1.0, 0, 0], [0.0, 0, 0]]], dtype=torch.float64)
    mask = torch.tensor([[True, True, False]])
    idx, _ = knn_query(pts[:, 2:], pts, mask, k=1)
    assert idx.tolist() == [[[1]]]
    idx, _ = farthest_point_sample(pts.flip(1), torch.ones(1, 3, dtype=torch.bool), 1)
    assert idx.tolist() == [[2]]  # farthest from the centroid (-1e-10 / 3, 0, 0)


def test_sampling_and_knn_errors_name_the_argument():
    coords, mask = torch.zeros(2, 5, 3), torch.ones(2, 5, dtype=torch.bool)
    with pytest.raises(ValueError, match=r"coords must have shape \[B, M, 3\]"):
        farthest_point_sample(torch.zeros(5, 3), mask, 2)
    with pytest.raises(ValueError, match="the mask of coords must be a bool"):
        farthest_point_sample(coords, mask.float(), 2)
    with pytest.raises(ValueError, match=r"query must have shape \[B, M, 3\]"):
        knn_query(torch.zeros(2, 4, 2), coords, mask, 2)
    with pytest.raises(ValueError, match="the mask of points"):
        knn_query(coords, coords, mask[:, :4], 2)
    with pytest.raises(ValueError, match="share the batch size"):
        knn_query(coords[:1], coords, mask, 2)
    with pytest.raises(ValueError, match="k must be >= 1"):
        knn_query(coords, coords, mask, 0)
