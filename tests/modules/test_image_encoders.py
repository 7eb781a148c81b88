import sys

import pytest
import torch
from tensordict import TensorDict

from sbp_rl.modules.encoders.image import DINOv2ImageEncoder, SmallCNN, make_image_encoder_module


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


class _FakeViT(torch.nn.Module):
    """A tiny stand-in for a timm ViT: a 14-px patch embedding after a class token."""

    num_features = 8
    num_prefix_tokens = 1

    def __init__(self):
        super().__init__()
        self.patch = torch.nn.Conv2d(3, 8, 14, stride=14)
        self.cls = torch.nn.Parameter(torch.randn(1, 1, 8))
        self.inputs = []

    def forward_features(self, x):
        self.inputs.append(x)
        patches = self.patch(x).flatten(2).transpose(1, 2)
        return torch.cat([self.cls.expand(x.shape[0], -1, -1), patches], dim=1)


@pytest.fixture
def fake_timm(monkeypatch):
    calls = []

    def create_model(name, pretrained=False, **kwargs):
        calls.append((name, pretrained, kwargs))
        return _FakeViT()

    monkeypatch.setitem(sys.modules, "timm", type(sys)("timm"))
    monkeypatch.setattr(sys.modules["timm"], "create_model", create_model, raising=False)
    return calls


def test_dinov2_resizes_normalises_pools_and_loads_local_weights(fake_timm, tmp_path):
    enc = DINOv2ImageEncoder(image_size=28, pool="mean", dtype=torch.float64)
    assert fake_timm[0] == ("vit_small_patch14_dinov2", False, {"num_classes": 0, "img_size": 28})
    assert enc.mean.dtype == enc.backbone.cls.dtype == torch.float64
    images = _images(2, 3, size=20)
    out = enc(images)
    assert out.shape == (2, 3, 8) and out.dtype == torch.float64 and not out.requires_grad
    x = enc.backbone.inputs[-1]
    assert x.shape == (6, 3, 28, 28)
    mean = torch.tensor([0.485, 0.456, 0.406], dtype=torch.float64)
    std = torch.tensor([0.229, 0.224, 0.225], dtype=torch.float64)
    # a constant image stays constant through the resize, then gets ImageNet-normalised
    enc(torch.full((1, 20, 20, 3), 255, dtype=torch.uint8))
    torch.testing.assert_close(enc.backbone.inputs[-1][0, :, 0, 0], (1.0 - mean) / std)
    tokens = enc.backbone.forward_features(x)
    torch.testing.assert_close(out.reshape(6, 8), tokens[:, 1:].mean(1))
    weights = tmp_path / "dinov2.pth"
    weights.write_bytes(b"")
    cls_enc = DINOv2ImageEncoder.from_pretrained(weights, image_size=28)
    name, pretrained, kwargs = fake_timm[-1]
    assert pretrained and kwargs["pretrained_cfg_overlay"] == {"file": str(weights)}
    cls_out = cls_enc(images)
    torch.testing.assert_close(cls_out[0, 0], cls_enc.backbone.cls[0, 0].detach())
