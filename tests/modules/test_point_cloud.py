import pytest
import torch
from tensordict import TensorDict

from sbp_rl.geometry import backproject
from sbp_rl.modules.baselines.point_cloud import PointCloudEncoder, make_point_cloud_module

H = W = 8
K = torch.tensor([[4.0, 0.0, 4.0], [0.0, 4.0, 4.0], [0.0, 0.0, 1.0]])


def _frame(batch=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    depth = torch.randint(300, 900, (batch, H, W, 1), generator=g).to(torch.int16)
    rgb = torch.randint(0, 256, (batch, H, W, 3), generator=g).to(torch.uint8)
    pose = torch.eye(4)[:3].expand(batch, 3, 4).clone()
    return depth, K.expand(batch, 3, 3), pose, rgb


def _encoder(**kw):
    torch.manual_seed(0)
    return PointCloudEncoder(16, (32,), 32, **kw)


def test_points_are_the_backprojected_strided_pixels():
    enc = _encoder(stride=2)
    depth, k, pose, _ = _frame()
    pose[:, :, 3] = torch.tensor([0.1, -0.2, 0.3])
    points, valid = enc.point_cloud(depth, k, pose)
    ref = backproject(depth, k, extrinsic_cv=pose)
    assert points.shape == (2, (H // 2) * (W // 2), 3) and valid.all()
    torch.testing.assert_close(points, ref.points[:, ::2, ::2].reshape(2, -1, 3))


def test_invalid_pixels_do_not_change_the_token_and_an_empty_frame_gives_zero():
    enc = _encoder(stride=1)
    depth, k, pose, rgb = _frame()
    depth[0, :3] = 0
    token = enc(depth, k, pose, rgb)
    rgb2 = rgb.clone()
    rgb2[0, :3] = 255 - rgb2[0, :3]
    torch.testing.assert_close(enc(depth, k, pose, rgb2), token)
    rgb2[0, 5] = 255 - rgb2[0, 5]  # a valid pixel's colour does matter
    assert not torch.allclose(enc(depth, k, pose, rgb2)[0], token[0])
    depth[1] = 0
    assert enc(depth, k, pose, rgb)[1].abs().sum() == 0


def test_float_colours_in_unit_range_equal_uint8():
    enc = _encoder()
    depth, k, pose, rgb = _frame()
    torch.testing.assert_close(enc(depth, k, pose, rgb.double() / 255), enc(depth, k, pose, rgb))


def test_world_frame_follows_the_camera_pose_camera_frame_does_not():
    depth, k, pose, rgb = _frame()
    moved = pose.clone()
    moved[:, :, 3] += 0.25
    world, camera = _encoder(frame="world"), _encoder(frame="camera")
    assert not torch.allclose(world(depth, k, pose, rgb), world(depth, k, moved, rgb))
    torch.testing.assert_close(camera(depth, k, pose, rgb), camera(depth, k, moved, rgb))


def test_far_and_bounds_drop_points_and_gradients_reach_the_mlp():
    enc = _encoder(far=0.6, bounds=([-1.0, -1.0, 0.0], [1.0, 1.0, 1.0]))
    depth, k, pose, rgb = _frame()
    _, valid = enc.point_cloud(depth, k, pose)
    kept = depth[:, ::2, ::2, 0].flatten(1) <= 600
    assert torch.equal(valid, kept)
    token = enc(depth, k, pose, rgb)
    # a random projection: the plain sum of a LayerNorm'd token has no gradient at all
    weights = torch.randn(token.shape, generator=torch.Generator().manual_seed(1))
    (token * weights).sum().backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in enc.parameters())


def test_module_keys_and_errors():
    enc = _encoder(use_rgb=False)
    module = make_point_cloud_module(enc, "hand")
    assert ("sensor_data", "hand", "rgb") not in module.in_keys
    depth, k, pose, _ = _frame(3)
    td = TensorDict(
        {
            "sensor_data": {"hand": {"depth": depth}},
            "sensor_param": {"hand": {"intrinsic_cv": k, "extrinsic_cv": pose}},
        },
        [3],
    )
    assert module(td)["pointcloud", "embedding"].shape == (3, 16)
    with pytest.raises(ValueError, match="needs rgb"):
        _encoder()(depth, k, pose)
    rgb = torch.zeros(3, H, W, 4, dtype=torch.uint8)
    with pytest.raises(ValueError, match="needs rgb"):
        _encoder()(depth, k, pose, rgb)
    with pytest.raises(ValueError, match="uint8 or floating point"):
        _encoder()(depth, k, pose, rgb[..., :3].int())
    with pytest.raises(ValueError, match="frame"):
        PointCloudEncoder(frame="robot")
