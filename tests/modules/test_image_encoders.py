import sys

import pytest
import torch
from tensordict import TensorDict

from sbp_rl.modules.image_encoders import DINOv2ImageEncoder, SmallCNN, make_image_encoder_module


def _images(*lead, size=24, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (*lead, size, size, 3), generator=g, dtype=torch.uint8)


@pytest.mark.parametrize("size", [8, 24, 64])
def test_small_cnn_shapes_any_size(size):
    cnn = SmallCNN(out_dim=12, channels=(4, 8))
    assert cnn(_images(3, size=size)).shape == (3, 12) and cnn.get_out_dim() == 12


def test_small_cnn_leading_dims_and_float_input():
    cnn = SmallCNN(out_dim=12, channels=(4, 8))
    imgs = _images(2, 3)
    out = cnn(imgs)
    assert out.shape == (2, 3, 12)
    torch.testing.assert_close(out[1], cnn(imgs[1]))
    torch.testing.assert_close(cnn(imgs.float() / 255.0), out)


def test_small_cnn_is_trainable():
    cnn = SmallCNN(out_dim=12, channels=(4, 8))
    cnn(_images(3)).square().sum().backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in cnn.parameters())


def test_small_cnn_rejects_channels_first():
    with pytest.raises(ValueError, match=r"\[..., H, W, 3\]"):
        SmallCNN(out_dim=4, channels=(4,))(torch.zeros(2, 3, 16, 16, dtype=torch.uint8))
    with pytest.raises(ValueError, match="uint8 or floating"):
        SmallCNN(out_dim=4, channels=(4,))(torch.zeros(2, 16, 16, 3, dtype=torch.int32))


def test_image_encoder_module_keys():
    module = make_image_encoder_module(SmallCNN(8, channels=(4,)), "hand_camera")
    assert module.in_keys == [("sensor_data", "hand_camera", "rgb")]
    td = TensorDict({"sensor_data": {"hand_camera": {"rgb": _images(2)}}}, [2])
    assert module(td)["image_features"].shape == (2, 8)


def test_dinov2_missing_weights_names_the_path(tmp_path):
    missing = tmp_path / "no_such_dinov2.pth"
    with pytest.raises(FileNotFoundError, match="no_such_dinov2.pth"):
        DINOv2ImageEncoder.from_pretrained(missing)


def test_dinov2_missing_timm_says_what_to_install(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "timm", None)  # makes `import timm` fail
    with pytest.raises(ImportError, match="vision"):
        DINOv2ImageEncoder()
    weights = tmp_path / "dinov2.pth"
    weights.write_bytes(b"")
    with pytest.raises(ImportError, match="vision"):
        DINOv2ImageEncoder.from_pretrained(weights)


def test_dinov2_bad_arguments():
    with pytest.raises(ValueError, match="multiple of the patch size"):
        DINOv2ImageEncoder(image_size=100)
    with pytest.raises(ValueError, match="pool"):
        DINOv2ImageEncoder(pool="max")


def test_dinov2_random_weights_forward_is_frozen():
    pytest.importorskip("timm")
    enc = DINOv2ImageEncoder(image_size=56)
    enc.train()
    assert not enc.backbone.training
    assert not any(p.requires_grad for p in enc.parameters())
    out = enc(_images(2, size=40))
    assert out.shape == (2, enc.get_out_dim()) and not out.requires_grad
