import pytest
import torch
from torch import nn

from sbp_rl.modules.points.rope3d import RoPE3D, RoPETransformerEncoder, RoPETransformerEncoderLayer


def _qkp(n=7, dim=12, seed=0):
    g = torch.Generator().manual_seed(seed)
    q = torch.randn(n, dim, generator=g, dtype=torch.float64)
    k = torch.randn(n, dim, generator=g, dtype=torch.float64)
    return q, k, torch.rand(n, 3, generator=g, dtype=torch.float64)


def test_scores_depend_only_on_relative_offsets():
    rope = RoPE3D(12, dtype=torch.float64)
    q, k, pos = _qkp()
    scores = rope(q, pos) @ rope(k, pos).T
    for shift in ([1.0, -2.0, 0.5], [10.0, 3.0, -7.0]):
        moved = pos + torch.tensor(shift, dtype=torch.float64)
        torch.testing.assert_close(rope(q, moved) @ rope(k, moved).T, scores)
    # <R(p_i) q_i, R(p_j) k_j> = <q_i, R(p_j - p_i) k_j>
    i, j = 2, 5
    ref = q[i] @ rope(k[j : j + 1], (pos[j] - pos[i])[None])[0]
    torch.testing.assert_close(scores[i, j], ref)
    # ... and they do depend on the offsets: moving one token changes its scores
    other = pos.clone()
    other[0] += 0.3
    assert not torch.allclose(rope(q, other) @ rope(k, other).T, scores)


def test_each_axis_rotates_its_own_channels_and_rotation_is_norm_preserving():
    rope = RoPE3D(18, dtype=torch.float64)
    x = torch.randn(4, 18, dtype=torch.float64)
    for axis in range(3):
        pos = torch.zeros(4, 3, dtype=torch.float64)
        pos[:, axis] = torch.rand(4, dtype=torch.float64) + 0.1
        out = rope(x, pos)
        changed = (out - x).abs().amax(0) > 1e-9
        assert changed[axis * 6 : (axis + 1) * 6].all() and changed.sum() == 6
        torch.testing.assert_close(out.norm(dim=-1), x.norm(dim=-1))


def test_tokens_without_position_are_not_rotated():
    rope = RoPE3D(6)
    x, pos = torch.randn(2, 5, 6), torch.randn(2, 5, 3)
    rotate = torch.tensor([[True, False, True, False, False]] * 2)
    out = rope(x, pos, rotate)
    torch.testing.assert_close(out[:, [1, 3, 4]], x[:, [1, 3, 4]])
    torch.testing.assert_close(out[:, [0, 2]], rope(x, pos)[:, [0, 2]])


def test_encoder_layer_without_positions_equals_pytorch_layer():
    torch.manual_seed(0)
    ref = nn.TransformerEncoderLayer(24, 2, 48, dropout=0.0, batch_first=True, norm_first=True)
    layer = RoPETransformerEncoderLayer(24, 2, 48, dropout=0.0)
    layer.load_state_dict(ref.state_dict())  # same parameter names
    x = torch.randn(3, 6, 24)
    pad = torch.zeros(3, 6, dtype=torch.bool)
    pad[1, 4:] = True
    torch.testing.assert_close(layer(x), ref(x))
    got = layer(x, key_padding_mask=pad)
    want = ref(x, src_key_padding_mask=pad)
    torch.testing.assert_close(got[~pad], want[~pad])


def test_encoder_is_translation_invariant_and_ignores_padded_tokens():
    torch.manual_seed(0)
    enc = RoPETransformerEncoder(2, 12, 2, 24, dropout=0.0, dtype=torch.float64).eval()
    x = torch.randn(2, 6, 12, dtype=torch.float64)
    pos = torch.rand(2, 6, 3, dtype=torch.float64)
    pad = torch.zeros(2, 6, dtype=torch.bool)
    pad[0, 5] = True
    out = enc(x, pos, key_padding_mask=pad)
    moved = enc(x, pos + torch.tensor([0.7, -1.2, 2.0], dtype=torch.float64), key_padding_mask=pad)
    torch.testing.assert_close(moved, out)
    junk = x.clone()
    junk[0, 5] = 1e3
    torch.testing.assert_close(enc(junk, pos, key_padding_mask=pad)[0, :5], out[0, :5])
    assert not torch.allclose(enc(x, pos * 2.0, key_padding_mask=pad), out)


def test_frequencies_span_the_wavelengths():
    # head_dim 6: one pair per axis, at the longest wavelength (a quarter turn per metre at 4 m)
    rope = RoPE3D(6, max_wavelength=4.0, dtype=torch.float64)
    x = torch.tensor([[1.0, 0.0, 1.0, 0.0, 1.0, 0.0]], dtype=torch.float64)
    out = rope(x, torch.tensor([[1.0, 2.0, -1.0]], dtype=torch.float64))
    want = torch.tensor([[0.0, 1.0, -1.0, 0.0, 0.0, -1.0]], dtype=torch.float64)
    torch.testing.assert_close(out, want)
    wide = RoPE3D(24, min_wavelength=0.1, max_wavelength=10.0, dtype=torch.float64)
    wavelengths = 2 * torch.pi / wide.frequencies
    torch.testing.assert_close(wavelengths, torch.logspace(1, -1, 4, dtype=torch.float64))


def test_reduced_precision_inputs_keep_accurate_phases():
    rope = RoPE3D(12)
    x, pos = torch.randn(5, 12), torch.rand(5, 3) * 3.0
    for dtype in (torch.float16, torch.bfloat16):
        out = rope(x.to(dtype), pos.to(dtype))
        assert out.dtype == dtype
        want = rope(x.to(dtype).float(), pos.to(dtype).float()).to(dtype)
        torch.testing.assert_close(out, want, rtol=0, atol=0)


def test_layer_with_positions_but_nothing_rotated_equals_pytorch_layer():
    torch.manual_seed(0)
    ref = nn.TransformerEncoderLayer(12, 2, 24, dropout=0.0, batch_first=True, norm_first=True)
    layer = RoPETransformerEncoderLayer(12, 2, 24, dropout=0.0)
    layer.load_state_dict(ref.state_dict())
    x, pos = torch.randn(2, 5, 12), torch.randn(2, 5, 3)
    none = torch.zeros(2, 5, dtype=torch.bool)
    torch.testing.assert_close(layer(x, pos, none), ref(x))
    assert not torch.allclose(layer(x, pos), ref(x))


def test_errors():
    with pytest.raises(ValueError, match="multiple of 6"):
        RoPE3D(8)
    with pytest.raises(ValueError, match="last dimension 12"):
        RoPE3D(12)(torch.zeros(2, 6), torch.zeros(2, 3))
    with pytest.raises(ValueError, match="rotate must be a bool"):
        RoPE3D(6)(torch.zeros(2, 6), torch.zeros(2, 3), torch.ones(2))
    with pytest.raises(ValueError, match="d_model / nhead must be a whole multiple of 6"):
        RoPETransformerEncoderLayer(16, 2)
    layer = RoPETransformerEncoderLayer(12, 2, 24)
    x = torch.zeros(2, 5, 12)
    with pytest.raises(ValueError, match=r"x must have shape \[B, T, 12\]"):
        layer(torch.zeros(5, 12))
    with pytest.raises(
        ValueError, match=r"positions must be a floating-point tensor of shape \[2, 5, 3\]"
    ):
        layer(x, torch.zeros(2, 4, 3))
    with pytest.raises(
        ValueError, match=r"key_padding_mask must be a bool tensor of shape \[2, 5\]"
    ):
        layer(x, key_padding_mask=torch.zeros(2, 5))
    with pytest.raises(ValueError, match="rotate needs positions"):
        layer(x, rotate=torch.ones(2, 5, dtype=torch.bool))
