"""Image encoders E_I: a small trainable CNN and frozen DINOv2 features (timm).

Both take ManiSkill's channels-last ``uint8 [..., H, W, 3]`` images (floats are read as already
in ``[0, 1]``) and give ``[..., F]`` features.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import torch
import torch.nn.functional as F
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torch import nn

from sbp_rl.keys import IMAGE_FEATURES, RGB, camera_key
from sbp_rl.modules.encoders._vision_import import import_module
from sbp_rl.modules.encoders.pixels import stride2_convs, to_float_nchw

__all__ = ["DINOv2ImageEncoder", "SmallCNN", "make_image_encoder_module"]

_IMAGENET_MEAN = (0.485, 0.456, 0.406)
_IMAGENET_STD = (0.229, 0.224, 0.225)


class SmallCNN(nn.Module):
    """A small trainable CNN: stride-2 3x3 convolutions, average pooling to a grid, a linear layer.

    Works for any image size (the pooled grid is fixed), on uint8 ``[..., H, W, 3]`` images.

    Args:
        out_dim (int): feature size ``F``. Defaults to ``256``.
        channels (Sequence[int]): output channels of each stride-2 convolution. Defaults to
            ``(32, 64, 64, 128)``.
        pool_size (int): side of the average-pooled grid fed to the linear layer. Defaults to ``2``.

    Keyword Args:
        device (torch.device, optional): device of the parameters. Defaults to ``None``.
        dtype (torch.dtype, optional): dtype of the parameters. Defaults to ``None``.

    Examples:
        >>> import torch
        >>> cnn = SmallCNN(out_dim=32, channels=(8, 16))
        >>> cnn(torch.zeros(2, 64, 64, 3, dtype=torch.uint8)).shape
        torch.Size([2, 32])
    """

    def __init__(
        self,
        out_dim: int = 256,
        channels: Sequence[int] = (32, 64, 64, 128),
        pool_size: int = 2,
        *,
        device: torch.device | str | None = None,
        dtype: torch.dtype | None = None,
    ) -> None:
        super().__init__()
        factory = {"device": device, "dtype": dtype}
        self.out_dim = out_dim
        layers = stride2_convs(channels, **factory)
        layers += [nn.AdaptiveAvgPool2d(pool_size), nn.Flatten()]
        self.convs = nn.Sequential(*layers)
        self.head = nn.Sequential(
            nn.Linear(channels[-1] * pool_size * pool_size, out_dim, **factory),
            nn.LayerNorm(out_dim, **factory),
        )

    def get_out_dim(self) -> int:
        """Size of the features."""
        return self.out_dim

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """Encode ``[..., H, W, 3]`` images into ``[..., out_dim]`` features."""
        x, lead = to_float_nchw(images, self.head[0].weight.dtype)
        return self.head(self.convs(x)).reshape(*lead, self.out_dim)


def _import_timm():
    try:
        return import_module("timm")
    except ImportError as err:
        raise ImportError(
            "DINOv2ImageEncoder needs timm, which is not installed: install the 'vision' extra "
            "(pip install 'sbp-rl[vision]')."
        ) from err


class DINOv2ImageEncoder(nn.Module):
    """Frozen DINOv2 ViT features via timm (weights from an explicit local file; nothing downloaded).

    Images are resized to ``image_size`` (a multiple of the patch size, 14), normalised with the
    ImageNet statistics, and encoded by the frozen ViT; the feature is the class token
    (``pool="cls"``) or the mean patch token (``pool="mean"``). The backbone's parameters get
    ``requires_grad=False``, it stays in eval mode and runs under :func:`torch.no_grad`.

    The constructor builds the architecture with random weights and touches neither disk nor
    network; load the weights with :meth:`load_weights` or build with :meth:`from_pretrained`.

    Args:
        model_name (str): timm model name. Defaults to ``"vit_small_patch14_dinov2"`` (ViT-S/14,
            384 features).
        image_size (int): input side after resizing. Defaults to ``224``.
        pool (str): ``"cls"`` or ``"mean"``. Defaults to ``"cls"``.

    Keyword Args:
        device (torch.device, optional): device of the backbone. Defaults to ``None``.
        dtype (torch.dtype, optional): dtype of the backbone and of the normalisation constants.
            Defaults to ``None`` (the default dtype).

    Raises:
        ImportError: if timm (the ``vision`` extra) is not installed.

    Examples:
        >>> try:  # weights come only from a local file, checked before timm is imported
        ...     encoder = DINOv2ImageEncoder.from_pretrained("/nonexistent/dinov2_vits14.pth")
        ... except FileNotFoundError as err:
        ...     print(err)
        DINOv2 weights not found at '/nonexistent/dinov2_vits14.pth': pass the path of a local checkpoint file (nothing is downloaded).
    """

    def __init__(
        self,
        model_name: str = "vit_small_patch14_dinov2",
        image_size: int = 224,
        pool: str = "cls",
        *,
        device: torch.device | str | None = None,
        dtype: torch.dtype | None = None,
    ) -> None:
        super().__init__()
        if pool not in ("cls", "mean"):
            raise ValueError(f"pool must be 'cls' or 'mean', got {pool!r}.")
        if image_size % 14:
            raise ValueError(
                f"image_size must be a multiple of the patch size 14, got {image_size}."
            )
        self.model_name = model_name
        self.image_size = image_size
        self.pool = pool
        factory = {"device": device, "dtype": dtype}
        self.register_buffer(
            "mean", torch.tensor(_IMAGENET_MEAN, **factory).view(1, 3, 1, 1), persistent=False
        )
        self.register_buffer(
            "std", torch.tensor(_IMAGENET_STD, **factory).view(1, 3, 1, 1), persistent=False
        )
        self.backbone = self._create_backbone(None)
        self.out_dim = int(self.backbone.num_features)

    def _create_backbone(self, weights_file: str | None) -> nn.Module:
        """The timm ViT, frozen, on the device and dtype of the normalisation buffers."""
        timm = _import_timm()
        kwargs = {"num_classes": 0, "img_size": self.image_size}
        if weights_file is None:
            backbone = timm.create_model(self.model_name, pretrained=False, **kwargs)
        else:  # timm reads the local file (no download) and converts its layout if needed.
            backbone = timm.create_model(
                self.model_name,
                pretrained=True,
                pretrained_cfg_overlay={"file": weights_file},
                **kwargs,
            )
        backbone.requires_grad_(False)
        backbone.eval()
        return backbone.to(device=self.mean.device, dtype=self.mean.dtype)

    @staticmethod
    def _check_path(path: str | os.PathLike) -> str:
        path = os.fspath(path)
        if not Path(path).is_file():
            raise FileNotFoundError(
                f"DINOv2 weights not found at '{path}': pass the path of a local checkpoint file "
                "(nothing is downloaded)."
            )
        return path

    @classmethod
    def from_pretrained(
        cls,
        path: str | os.PathLike,
        model_name: str = "vit_small_patch14_dinov2",
        image_size: int = 224,
        pool: str = "cls",
        *,
        device: torch.device | str | None = None,
        dtype: torch.dtype | None = None,
    ) -> DINOv2ImageEncoder:
        """Build the encoder and load its weights from the local checkpoint ``path``.

        The checkpoint may be in timm's or the original DINOv2 layout (timm converts it and
        resamples the position embedding to ``image_size``).

        Raises:
            FileNotFoundError: naming ``path`` if no file is there (checked before timm is needed).
            ImportError: if timm (the ``vision`` extra) is not installed.
        """
        path = cls._check_path(path)
        encoder = cls(model_name, image_size, pool, device=device, dtype=dtype)
        encoder.load_weights(path)
        return encoder

    def load_weights(self, path: str | os.PathLike) -> None:
        """Load the backbone's weights from the local checkpoint ``path`` (see :meth:`from_pretrained`)."""
        path = self._check_path(path)
        self.backbone = self._create_backbone(path)

    def get_out_dim(self) -> int:
        """Size of the features (384 for ViT-S/14)."""
        return self.out_dim

    def train(self, mode: bool = True) -> DINOv2ImageEncoder:
        """The frozen backbone stays in eval mode."""
        super().train(mode)
        self.backbone.eval()
        return self

    @torch.no_grad()
    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """Encode ``[..., H, W, 3]`` images into ``[..., out_dim]`` frozen features."""
        x, lead = to_float_nchw(images, self.mean.dtype)
        if x.shape[-2:] != (self.image_size, self.image_size):
            x = F.interpolate(x, size=(self.image_size,) * 2, mode="bilinear", align_corners=False)
        x = (x - self.mean) / self.std
        tokens = self.backbone.forward_features(x)  # [N, prefix + patches, F]
        if self.pool == "cls":
            feats = tokens[:, 0]
        else:
            feats = tokens[:, getattr(self.backbone, "num_prefix_tokens", 1) :].mean(1)
        return feats.reshape(*lead, self.out_dim)


def make_image_encoder_module(
    encoder: nn.Module,
    camera: str = "base_camera",
    *,
    in_key: NestedKey | None = None,
    out_key: NestedKey = IMAGE_FEATURES,
) -> TensorDictModule:
    """Wrap an image encoder as a TensorDictModule reading one camera's RGB image.

    Args:
        encoder (nn.Module): :class:`SmallCNN`, :class:`DINOv2ImageEncoder` or any module
            mapping ``[..., H, W, 3]`` images to ``[..., F]``.
        camera (str): ManiSkill camera name. Defaults to ``"base_camera"``.

    Keyword Args:
        in_key (NestedKey, optional): image key. Defaults to ``("sensor_data", camera, "rgb")``.
        out_key (NestedKey): features key. Defaults to ``"image_features"``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> module = make_image_encoder_module(SmallCNN(16, channels=(8,)), "hand")
        >>> td = TensorDict(
        ...     {"sensor_data": {"hand": {"rgb": torch.zeros(2, 32, 32, 3, dtype=torch.uint8)}}}, [2]
        ... )
        >>> module(td)["image_features"].shape
        torch.Size([2, 16])
    """
    key = in_key if in_key is not None else camera_key(camera, RGB)
    return TensorDictModule(encoder, in_keys=[key], out_keys=[out_key])
