import pytest
import torch
from torch import nn
from torch.testing import assert_close

from sbp_rl.modules.decoder import LatentDecoder, cosine_loss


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
