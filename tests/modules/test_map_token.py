import pytest
import torch
from tensordict import TensorDict
from torch import nn

from sbp_rl.modules.points.attention_pool import AttentionPool
from sbp_rl.modules.points.point_transformer import PointTransformerAggregator
from sbp_rl.modules.points.pointnet import PointNetAggregator
from sbp_rl.modules.policy.map_token import MapTokenEncoder, make_map_token_module

LATENT, EMB = 4, 10


def _decoder():
    return nn.Sequential(nn.Linear(LATENT, 16), nn.Dropout(0.5), nn.ReLU(), nn.Linear(16, EMB))


def _encoder(kind="pointnet"):
    torch.manual_seed(0)
    if kind == "pointnet":
        agg = PointNetAggregator(EMB, out_dim=16, hidden_dims=(16,))
    else:
        agg = PointTransformerAggregator(EMB, dims=(8, 16), num_samples=(12, 5), num_neighbors=4)
    return MapTokenEncoder(_decoder(), agg, AttentionPool(16, num_heads=2, out_dim=12))


def _map(batch=3, m=30, counts=(30, 9, 0), seed=0):
    g = torch.Generator().manual_seed(seed)
    latent = torch.randn(batch, m, LATENT, generator=g)
    coords = torch.randn(batch, m, 3, generator=g)
    mask = torch.arange(m).expand(batch, m) < torch.tensor(counts).unsqueeze(-1)
    return latent, coords, mask


@pytest.mark.parametrize("kind", ["pointnet", "point_transformer"])
def test_token_shape_padding_and_empty_mask(kind):
    enc = _encoder(kind)
    latent, coords, mask = _map()
    token = enc(latent, coords, mask)
    assert token.shape == (3, 12) and enc.get_out_dim() == 12
    assert token[2].abs().sum() == 0 and torch.isfinite(token).all()
    junk_l, junk_c = latent.clone(), coords.clone()
    junk_l[~mask], junk_c[~mask] = 1e3, -7.0
    torch.testing.assert_close(enc(junk_l, junk_c, mask), token)
    # Env 1 holds 9 vertices: padding to 30 or not gives the same token.
    torch.testing.assert_close(enc(latent[1:2, :9], coords[1:2, :9], mask[1:2, :9]), token[1:2])


@pytest.mark.parametrize("kind", ["pointnet", "point_transformer"])
def test_token_invariant_to_vertex_order(kind):
    enc = _encoder(kind)
    latent, coords, mask = _map()
    perm = torch.randperm(30, generator=torch.Generator().manual_seed(2))
    torch.testing.assert_close(
        enc(latent[:, perm], coords[:, perm], mask[:, perm]), enc(latent, coords, mask)
    )


def test_decoder_frozen_and_no_gradient_to_latents():
    enc = _encoder()
    enc.train()
    assert not enc.decoder.training and enc.aggregator.training
    assert not any(p.requires_grad for p in enc.decoder.parameters())
    latent, coords, mask = _map()
    latent.requires_grad_(True)
    coords.requires_grad_(True)
    t1 = enc(latent, coords, mask)
    t2 = enc(latent, coords, mask)
    torch.testing.assert_close(t1, t2)  # the decoder's dropout is off: it stays in eval mode
    t1.square().sum().backward()
    assert latent.grad is None and coords.grad is None
    assert all(p.grad is None for p in enc.decoder.parameters())
    assert all(p.grad is not None for p in enc.aggregator.parameters())
    assert all(p.grad is not None for p in enc.pool.parameters())


def test_empty_map_backward_is_finite():
    enc = _encoder("point_transformer")
    latent, coords, mask = _map(counts=(0, 0, 0))
    token = enc(latent, coords, mask)
    assert token.abs().sum() == 0
    (token.sum() + 0.0).backward()
    assert all(torch.isfinite(p.grad).all() for p in enc.parameters() if p.grad is not None)


def test_attention_map_for_pictures():
    enc = _encoder("point_transformer")
    latent, coords, mask = _map()
    points = enc.attention_map(latent, coords, mask)
    assert points.coords.shape == (3, 5, 3) and points.features.shape == (3, 5, 2)
    torch.testing.assert_close(points.features[0].sum(0), torch.ones(2))


def test_tensordict_module_keys():
    enc = _encoder()
    module = make_map_token_module(enc)
    assert module.in_keys == [("map", "latent"), ("map", "coords"), ("map", "mask")]
    latent, coords, mask = _map()
    td = TensorDict({"map": {"latent": latent, "coords": coords, "mask": mask}}, [3])
    torch.testing.assert_close(module(td)["map_token"], enc(latent, coords, mask))
    custom = make_map_token_module(enc, in_keys=["l", "c", "m"], out_key=("policy", "tok"))
    td2 = custom(TensorDict({"l": latent, "c": coords, "m": mask}, [3]))
    assert td2["policy", "tok"].shape == (3, 12)
    with pytest.raises(ValueError, match="latent, coords, mask"):
        make_map_token_module(enc, in_keys=["l", "c"])


def test_with_the_project_latent_decoder():
    from sbp_rl.modules.latent_map.decoder import LatentDecoder

    decoder = LatentDecoder(LATENT, EMB, hidden_dim=16)
    before = {k: v.clone() for k, v in decoder.state_dict().items()}
    enc = MapTokenEncoder(
        decoder, PointNetAggregator(EMB, out_dim=16), AttentionPool(16, num_heads=2)
    )
    latent, coords, mask = _map()
    opt = torch.optim.SGD(enc.parameters(), lr=0.1)
    enc(latent, coords, mask).square().sum().backward()
    opt.step()
    for k, v in decoder.state_dict().items():
        torch.testing.assert_close(v, before[k])


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
def test_cuda_matches_cpu():
    enc = _encoder("point_transformer")
    latent, coords, mask = _map()
    ref = enc(latent, coords, mask)
    dev = torch.device("cuda")
    out = enc.to(dev)(latent.to(dev), coords.to(dev), mask.to(dev))
    assert out.device.type == "cuda"
    torch.testing.assert_close(out.cpu(), ref, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("aggregator", ["pointnet", "point_transformer"])
def test_make_map_token_encoder_from_a_recipe_group(aggregator):
    from sbp_rl.modules.latent_map.decoder import LatentDecoder
    from sbp_rl.modules.points.point_transformer import PointTransformerAggregator
    from sbp_rl.modules.policy.map_token import make_map_token_encoder

    token = {
        "dim": 6,
        "aggregator": aggregator,
        "num_heads": 2,
        "pointnet": {"hidden_dims": [8], "out_dim": 8},
        "point_transformer": {"dims": [8, 12], "num_samples": [10, 4], "num_neighbors": 3},
    }
    decoder = LatentDecoder(4, 10, 8, 2)
    enc = make_map_token_encoder(decoder, token)
    assert enc.decoder is decoder
    assert isinstance(enc.aggregator, PointTransformerAggregator) == (aggregator != "pointnet")
    out = enc(torch.randn(2, 16, 4), torch.randn(2, 16, 3), torch.ones(2, 16, dtype=torch.bool))
    assert out.shape == (2, 6)
    with pytest.raises(ValueError, match="map_token.aggregator"):
        make_map_token_encoder(decoder, {**token, "aggregator": "mlp"})


def test_a_new_aggregator_is_one_registered_factory():
    """A toy aggregator (the vertices' mean feature, as one point at the origin) written in one
    place, the decorator, is built from a token config that names it, and the recipes' checks
    know it."""
    from sbp_rl.modules.latent_map.decoder import LatentDecoder
    from sbp_rl.modules.points.pointnet import PointSet
    from sbp_rl.modules.points.registry import AGGREGATORS, register_aggregator
    from sbp_rl.modules.policy.map_token import make_map_token_encoder

    class MeanPoint(torch.nn.Module):
        def forward(self, coords, features, mask):
            weight = mask.unsqueeze(-1).to(features.dtype)
            mean = (features * weight).sum(-2, keepdim=True) / weight.sum(-2, keepdim=True)
            return PointSet(coords[..., :1, :] * 0, mean, mask.any(-1, keepdim=True))

    @register_aggregator("toy_mean")
    def toy(in_dim, group, device=None):
        return MeanPoint(), in_dim

    try:
        token = {"dim": 5, "aggregator": "toy_mean", "num_heads": 1}
        enc = make_map_token_encoder(LatentDecoder(4, 10, 8, 2), token)
        assert isinstance(enc.aggregator, MeanPoint)
        out = enc(torch.randn(2, 16, 4), torch.randn(2, 16, 3), torch.ones(2, 16, dtype=torch.bool))
        assert out.shape == (2, 5)
        with pytest.raises(ValueError, match="registered already"):
            register_aggregator("toy_mean")(lambda in_dim, group, device=None: None)
    finally:
        AGGREGATORS.pop("toy_mean")
    with pytest.raises(
        ValueError, match=r"one of \['point_transformer', 'pointnet'\], got 'toy_mean'"
    ):
        make_map_token_encoder(LatentDecoder(4, 10, 8, 2), token)


@pytest.mark.parametrize("kind", ["pointnet", "point_transformer"])
def test_samples_sharing_a_map_are_encoded_once(kind):
    enc = _encoder(kind)
    latent, coords, mask = _map(batch=3, counts=(30, 9, 17))
    # A batch of 7 samples holding 3 distinct maps; sample 5 repeats map 1 with junk padding.
    index = torch.tensor([0, 1, 1, 2, 0, 1, 2])
    lat, pts, msk = latent[index].clone(), coords[index].clone(), mask[index].clone()
    lat[5, 9:], pts[5, 9:] = float("nan"), 5.0
    seen = []
    enc.aggregator.register_forward_hook(lambda m, args, out: seen.append(args[0].shape[0]))
    token = enc(lat, pts, msk)
    assert seen == [3]  # 3 encodings for 7 samples
    ref = torch.cat([enc(latent[i : i + 1], coords[i : i + 1], mask[i : i + 1]) for i in index])
    torch.testing.assert_close(token, ref)
    # Gradients of the trained parts equal those of encoding every sample on its own.
    weights = torch.randn(7, 12, generator=torch.Generator().manual_seed(3))
    trained = [p for p in enc.parameters() if p.requires_grad]  # aggregator and pool
    grads = torch.autograd.grad((token * weights).sum(), trained)
    ref_grads = torch.autograd.grad((ref * weights).sum(), trained)
    for g, r in zip(grads, ref_grads, strict=True):
        torch.testing.assert_close(g, r)
    # Maps that differ in one real vertex are two maps.
    lat[4, 0, 0] += 1e-6
    seen.clear()
    enc(lat, pts, msk)
    assert seen == [4]


def test_distinct_maps_under_vmap_encode_each_sample():
    enc = _encoder()
    latent, coords, mask = _map(batch=2, counts=(30, 9))
    stacked = [torch.stack([x, x]) for x in (latent, coords, mask)]  # [2, 2, ...]: both copies
    out = torch.vmap(enc)(*stacked)
    torch.testing.assert_close(out, enc(latent, coords, mask).expand(2, -1, -1))


def test_distinct_maps_over_several_batch_dims():
    enc = _encoder()
    latent, coords, mask = _map(batch=2, counts=(30, 9))
    index = torch.tensor([[0, 1, 1], [1, 0, 0]])  # [workers, time] as a collector hands them out
    seen = []
    enc.aggregator.register_forward_hook(lambda m, args, out: seen.append(args[0].shape[0]))
    token = enc(latent[index], coords[index], mask[index])
    assert token.shape == (2, 3, 12) and seen == [2]
    torch.testing.assert_close(token, enc(latent, coords, mask)[index])
