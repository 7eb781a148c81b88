import pytest
import torch
import torch.nn.functional as F
from torch import nn
from torch.testing import assert_close

from sbp_rl.modules.latent_map.decoder import LatentDecoder, cosine_loss


def test_architecture_and_shapes():
    dec = LatentDecoder(64, 768)
    kinds = [type(m) for m in dec.net]
    assert kinds == [nn.Linear, nn.LayerNorm, nn.ReLU] * 2 + [nn.Linear]
    assert [m.out_features for m in dec.net if isinstance(m, nn.Linear)] == [240, 240, 768]
    assert dec(torch.randn(3, 5, 64)).shape == (3, 5, 768)
    assert [type(m) for m in LatentDecoder(8, 4, num_layers=1).net] == [nn.Linear]
    assert LatentDecoder(8, 4, dtype=torch.float64).net[0].weight.dtype == torch.float64
    with pytest.raises(ValueError, match="last dimension 64"):
        dec(torch.zeros(2, 63))
    with pytest.raises(ValueError, match="num_layers"):
        LatentDecoder(8, 4, num_layers=0)


def test_the_papers_decoder_preset():
    """LayerNorm + ReLU after each of four hidden layers of 240, Kaiming-normal weights for ReLU
    (std sqrt(2 / fan_in)) and zero biases."""
    torch.manual_seed(0)
    d = LatentDecoder.paper(64, 768)
    linears = [m for m in d.net if isinstance(m, torch.nn.Linear)]
    assert [(m.in_features, m.out_features) for m in linears] == [
        (64, 240),
        (240, 240),
        (240, 240),
        (240, 240),
        (240, 768),
    ]
    assert sum(isinstance(m, torch.nn.LayerNorm) for m in d.net) == 4
    for m in linears:
        assert m.bias.eq(0).all()
        assert abs(m.weight.std().item() / (2 / m.in_features) ** 0.5 - 1) < 0.05
    default = LatentDecoder(64, 768, 240, 5)
    assert not default.net[0].bias.eq(0).all()  # nn.Linear's own initialisation
    with pytest.raises(ValueError, match="init must be 'default' or 'kaiming'"):
        LatentDecoder(4, 4, init="xavier")


def test_fingerprint_tracks_weights_and_architecture():
    torch.manual_seed(0)
    dec = LatentDecoder(16, 8, hidden_dim=32)
    fp = dec.fingerprint()
    assert len(fp) == 16 and int(fp, 16) >= 0
    assert dec.fingerprint() == fp
    copy = LatentDecoder(16, 8, hidden_dim=32)
    assert copy.fingerprint() != fp
    copy.load_state_dict(dec.state_dict())
    assert copy.fingerprint() == fp
    with torch.no_grad():
        copy.net[3].bias[0] += 1e-6
    assert copy.fingerprint() != fp
    assert LatentDecoder(16, 8, hidden_dim=32).double().fingerprint() != fp


def test_cosine_loss():
    pred = torch.tensor([[1.0, 0.0], [0.0, 2.0], [float("nan"), 1.0]])
    target = torch.tensor([[3.0, 0.0], [1.0, 0.0], [1.0, 1.0]])
    mask = torch.tensor([True, True, False])
    assert_close(cosine_loss(pred[:2], target[:2]), torch.tensor(0.5))
    assert_close(cosine_loss(pred, target, mask), torch.tensor(0.5))  # NaN row masked out
    x = torch.randn(4, 6, requires_grad=True)
    loss = cosine_loss(x, torch.randn(4, 6), torch.zeros(4, dtype=torch.bool))
    loss.backward()
    assert loss.item() == 0.0 and (x.grad == 0).all()
    with pytest.raises(ValueError, match=r"mask must have shape \(4,\)"):
        cosine_loss(x, x, torch.ones(4, 6, dtype=torch.bool))


@pytest.mark.parametrize("num_layers", [1, 2, 3])
def test_cosine_loss_and_grad_equals_autograd(num_layers):
    torch.manual_seed(num_layers)
    dec = LatentDecoder(6, 5, hidden_dim=7, num_layers=num_layers).double().requires_grad_(False)
    with torch.no_grad():  # non-trivial LayerNorm affines
        for m in dec.net:
            if isinstance(m, nn.LayerNorm):
                m.weight.uniform_(0.5, 1.5)
                m.bias.normal_()
    z = torch.randn(9, 6, dtype=torch.float64)
    targets = torch.randn(9, 5, dtype=torch.float64)
    targets[3] = 0.0  # a zero target counts as cos = 0
    weight = torch.rand(9, dtype=torch.float64)
    weight[4] = 0.0
    before = {k: v.clone() for k, v in dec.state_dict().items()}

    loss, grad = dec.cosine_loss_and_grad(z, F.normalize(targets, dim=-1, eps=1e-8), weight)

    leaf = z.clone().requires_grad_()
    ref = ((1 - F.cosine_similarity(dec(leaf), targets, dim=-1)) * weight).sum()
    (ref_grad,) = torch.autograd.grad(ref, leaf)
    assert_close(loss, ref)
    assert_close(grad, ref_grad)
    assert grad[4].abs().max() == 0 and grad[3].abs().max() == 0
    assert all(torch.equal(v, before[k]) for k, v in dec.state_dict().items())
    assert all(p.grad is None for p in dec.parameters())
    with pytest.raises(ValueError, match=r"latents must be \[N, 6\] with N = 9"):
        dec.cosine_loss_and_grad(z[None], targets, weight)


@pytest.mark.parametrize("scale,z_scale", [(1e-8, 0.0), (1e-12, 1.0), (1e-8, 1.0)])
def test_cosine_loss_and_grad_where_the_prediction_norm_is_clamped(scale, z_scale):
    dec = LatentDecoder(2, 3, num_layers=1).double().requires_grad_(False)
    with torch.no_grad():  # |D(z)| = 0, about 1e-12 or 0.5 eps (<= eps: the norm is clamped)
        dec.net[0].weight.copy_(scale * torch.tensor([[1.0, 2.0], [-1.0, 0.5], [3.0, 1.0]]))
        dec.net[0].bias.zero_()
    z = z_scale * torch.tensor([[0.3, -0.7], [-0.2, 0.4]], dtype=torch.float64)
    target = torch.tensor([[1.0, 2.0, 2.0], [0.5, -1.0, 0.0]], dtype=torch.float64)
    ref, ref_grad = _autograd_loss_and_grad(dec, z, target, torch.ones(2, dtype=torch.float64))
    loss, grad = dec.cosine_loss_and_grad(z, F.normalize(target, dim=-1), torch.ones(2).double())
    assert_close(loss, ref)
    assert_close(grad, ref_grad, rtol=1e-10, atol=0)
    assert grad.abs().min() > 1e-6  # about t / eps @ W: far from zero


def _autograd_loss_and_grad(dec, z, targets, weight):
    leaf = z.clone().requires_grad_()
    with torch.enable_grad():
        ref = ((1 - F.cosine_similarity(dec(leaf), targets, dim=-1)) * weight).sum()
        (ref_grad,) = torch.autograd.grad(ref, leaf)
    return ref.detach(), ref_grad


def test_cosine_objective_in_float32_at_the_sizes_of_online_mapping():
    torch.manual_seed(0)
    dec = LatentDecoder(64, 384).requires_grad_(False)  # 240 hidden: the last layer is 384 x 240
    z = torch.randn(41, 64)
    targets = torch.randn(41, 384)
    weight = torch.full((41,), 1 / 41)
    objective = dec.cosine_objective(F.normalize(targets, dim=-1, eps=1e-8), weight)
    for _ in range(3):  # one objective, many latents
        loss, grad = objective(z)
        ref, ref_grad = _autograd_loss_and_grad(dec, z, targets, weight)
        assert_close(loss, ref, rtol=1e-5, atol=1e-6)
        assert_close(grad, ref_grad, rtol=1e-4, atol=1e-7)
        z = z - 100.0 * grad
    with pytest.raises(ValueError, match=r"unit_targets must be \[N, 384\] and weight \[N\]"):
        dec.cosine_objective(targets, weight[:-1])


def test_cosine_objective_where_the_last_layer_cancels_in_float32():
    # b = -W h for the hidden output of z[0]: |y| = |W h + b| is 0 up to rounding there, and
    # |y|^2 from W^T W would be pure rounding error; the objective must still match autograd.
    torch.manual_seed(1)
    dec = LatentDecoder(8, 32, hidden_dim=16).requires_grad_(False)
    z = torch.randn(5, 8)
    hidden = dec.net[:-1](z)
    with torch.no_grad():
        dec.net[-1].bias.copy_(-(dec.net[-1].weight @ hidden[0]) + 1e-3 * torch.randn(32))
    targets = torch.randn(5, 32)
    weight = torch.ones(5)
    loss, grad = dec.cosine_loss_and_grad(z, F.normalize(targets, dim=-1), weight)
    ref, ref_grad = _autograd_loss_and_grad(dec, z, targets, weight)
    assert_close(loss, ref, rtol=1e-5, atol=1e-5)
    assert_close(grad, ref_grad, rtol=1e-4, atol=1e-5)


def test_cosine_objective_where_the_hidden_features_lie_near_the_null_space_of_w():
    # |W h| tiny against |W| |h|: W^T W h is rounding noise there, yet the loss must stay exact.
    for seed in range(20):
        torch.manual_seed(seed)
        dec = LatentDecoder(4, 3, hidden_dim=8, num_layers=2).requires_grad_(False)
        z = torch.randn(2, 4)
        h = dec.net[:-1](z)[:1]
        with torch.no_grad():
            off_h = torch.eye(8) - torch.linalg.pinv(h) @ h
            dec.net[-1].weight.copy_(100 * dec.net[-1].weight @ off_h)
            dec.net[-1].bias.mul_(1e-2)
        targets, weight = torch.randn(2, 3), torch.ones(2)
        loss, grad = dec.cosine_loss_and_grad(z, F.normalize(targets, dim=-1), weight)
        ref, ref_grad = _autograd_loss_and_grad(dec, z, targets, weight)
        assert_close(loss, ref, rtol=1e-5, atol=1e-5)
        assert_close(grad, ref_grad, rtol=1e-3, atol=1e-5 * ref_grad.abs().max().item())


def test_cosine_objective_after_a_dtype_move():
    torch.manual_seed(3)
    dec = LatentDecoder(6, 12, hidden_dim=10).requires_grad_(False)
    z, targets, weight = torch.randn(4, 6), torch.randn(4, 12), torch.ones(4)
    for dtype in (torch.float32, torch.float64, torch.float32):
        dec = dec.to(dtype)
        z, targets, weight = z.to(dtype), targets.to(dtype), weight.to(dtype)
        loss, grad = dec.cosine_loss_and_grad(z, F.normalize(targets, dim=-1), weight)
        ref, ref_grad = _autograd_loss_and_grad(dec, z, targets, weight)
        assert grad.dtype == dtype
        assert_close(loss, ref)
        assert_close(grad, ref_grad)
    with pytest.raises(ValueError, match="the decoder's dtype torch.float32"):
        dec.cosine_objective(targets.double(), weight)


def test_cosine_objective_follows_in_place_edits_of_the_weights():
    torch.manual_seed(2)
    dec = LatentDecoder(6, 12, hidden_dim=10).double().requires_grad_(False)
    z, targets, weight = torch.randn(4, 6).double(), torch.randn(4, 12).double(), torch.ones(4)
    unit = F.normalize(targets, dim=-1).double()
    dec.cosine_loss_and_grad(z, unit, weight.double())  # caches W^T W
    dec.net[-1].weight.data.mul_(-0.5)  # .data: no version bump, the cache must still notice
    dec.net[-1].bias.data.add_(1.0)
    loss, grad = dec.cosine_loss_and_grad(z, unit, weight.double())
    ref, ref_grad = _autograd_loss_and_grad(dec, z, targets, weight.double())
    assert_close(loss, ref)
    assert_close(grad, ref_grad)
