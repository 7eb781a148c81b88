import math

import pytest
import torch

from sbp_rl.modules.points.encoding import SinusoidalEncoding


@pytest.mark.parametrize(
    ("in_dim", "num_frequencies", "include_input", "expected"),
    [(3, 6, True, 39), (3, 4, False, 24), (2, 0, True, 2), (1, 10, True, 21)],
)
def test_out_dim_and_shape(in_dim, num_frequencies, include_input, expected):
    enc = SinusoidalEncoding(in_dim, num_frequencies, include_input=include_input)
    assert enc.out_dim == enc.get_out_dim() == expected
    assert enc(torch.randn(4, 7, in_dim)).shape == (4, 7, expected)


def test_values_follow_nerf_formula():
    enc = SinusoidalEncoding(2, 3, min_freq_exp=-1.0, scale=math.pi)
    x = torch.randn(5, 2)
    freqs = math.pi * 2.0 ** torch.tensor([-1.0, 0.0, 1.0])
    torch.testing.assert_close(enc.frequencies, freqs)
    out = enc(x)
    scaled = (x[:, :, None] * freqs).flatten(1)  # dim-major: x0 f0, x0 f1, ..., x1 f0, ...
    torch.testing.assert_close(out[:, :2], x)
    torch.testing.assert_close(out[:, 2:8], torch.sin(scaled))
    torch.testing.assert_close(out[:, 8:], torch.cos(scaled))


def test_max_freq_exp_spacing():
    enc = SinusoidalEncoding(3, 5, min_freq_exp=0.0, max_freq_exp=2.0, scale=1.0)
    torch.testing.assert_close(enc.frequencies, 2.0 ** torch.linspace(0, 2, 5))


def test_buffer_not_in_state_dict_and_moves_with_dtype():
    enc = SinusoidalEncoding(3, 4)
    assert "frequencies" not in enc.state_dict()
    enc64 = enc.to(torch.float64)
    assert enc64.frequencies.dtype == torch.float64
    assert enc64(torch.randn(2, 3, dtype=torch.float64)).dtype == torch.float64


def test_bad_input_raises():
    enc = SinusoidalEncoding(3, 4)
    with pytest.raises(ValueError, match="last dimension 3"):
        enc(torch.randn(2, 4))
    with pytest.raises(ValueError, match="no features"):
        SinusoidalEncoding(3, 0, include_input=False)
