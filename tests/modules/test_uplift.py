import pytest
import torch
from tensordict import TensorDict

from sbp_rl.geometry import backproject_patches
from sbp_rl.modules.baselines.uplift import UpliftedPatchTokens, make_uplift_module

K = torch.tensor([[8.0, 0.0, 8.0], [0.0, 8.0, 8.0], [0.0, 0.0, 1.0]])


def _frame(batch=2):
    g = torch.Generator().manual_seed(0)
    rgb = torch.randint(0, 256, (batch, 16, 16, 3), generator=g).to(torch.uint8)
    depth = torch.randint(300, 900, (batch, 16, 16, 1), generator=g).to(torch.int16)
    pose = torch.eye(4)[:3].expand(batch, 3, 4).clone()
    pose[:, :, 3] = torch.tensor([0.2, 0.0, -0.1])
    return rgb, depth, K.expand(batch, 3, 3), pose


def test_one_token_per_cell_at_its_patch_point():
    torch.manual_seed(0)
    enc = UpliftedPatchTokens(12, (4, 4))
    rgb, depth, k, pose = _frame()
    depth[1, 4:8, 0:4] = 0  # the patch of cell (1, 0) has no depth
    tokens, coords, mask = enc(rgb, depth, k, pose)
    assert tokens.shape == (2, 16, 12) and coords.shape == (2, 16, 3)
    ref = backproject_patches(depth, k, (4, 4), extrinsic_cv=pose)
    torch.testing.assert_close(coords, ref.points.reshape(2, 16, 3))
    assert torch.equal(mask, ref.valid.reshape(2, 16)) and not mask[1, 4] and mask[0].all()


def test_token_features_are_local_and_trainable():
    torch.manual_seed(0)
    enc = UpliftedPatchTokens(12, (4, 4))
    rgb, depth, k, pose = _frame(1)
    tokens, _, _ = enc(rgb, depth, k, pose)
    other = rgb.clone()
    other[0, 12:, 12:] = 255 - other[0, 12:, 12:]  # only the last cell's pixels (and its halo)
    changed = (enc(other, depth, k, pose)[0] - tokens).abs().amax(-1)[0] > 1e-6
    assert changed[15] and not changed[0]
    tokens.sum().backward()
    assert all(p.grad is not None for p in enc.parameters())


def test_module_and_errors():
    module = make_uplift_module(UpliftedPatchTokens(8, (4,)), "hand")
    rgb, depth, k, pose = _frame(3)
    td = TensorDict(
        {
            "sensor_data": {"hand": {"rgb": rgb, "depth": depth}},
            "sensor_param": {"hand": {"intrinsic_cv": k, "extrinsic_cv": pose}},
        },
        [3],
    )
    out = module(td)
    assert out["uplift", "tokens"].shape == (3, 64, 8) and out["uplift", "mask"].shape == (3, 64)
    with pytest.raises(ValueError, match="share"):
        UpliftedPatchTokens(8, (4,))(rgb[:, :8], depth, k, pose)
    with pytest.raises(ValueError, match="at least one convolution"):
        UpliftedPatchTokens(8, ())
