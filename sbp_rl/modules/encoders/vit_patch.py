"""ViT patch encoders: frozen DINOv2 (timm) and EVA-CLIP (open_clip) patch tokens.

Both need the ``vision`` extra (timm, open_clip_torch, and torchvision under them) and load
weights only from a local file or folder: nothing is downloaded. Their constructors build the
architecture with random weights (for shapes and tests); :meth:`from_pretrained` /
:meth:`load_weights` load real weights.
"""

from __future__ import annotations

import abc
import os
from pathlib import Path
from types import ModuleType
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from sbp_rl.modules.encoders._vision_import import import_module
from sbp_rl.modules.encoders.patch import PatchEncoder

__all__ = ["DINOv2PatchEncoder", "EVACLIPPatchEncoder"]

_WEIGHT_SUFFIXES = (".safetensors", ".pth", ".pt", ".bin")


def _import_vision(module: str, needed_by: str) -> ModuleType:
    """Import ``timm`` or ``open_clip`` with a clear error when the ``vision`` extra is missing."""
    try:
        return import_module(module)
    except ImportError as e:
        raise ImportError(
            f"{needed_by} needs {module}, which is not installed (or one of its dependencies, "
            f"such as torchvision, is missing): {e}. Install the 'vision' extra: "
            "pip install 'sbp-rl[vision]'"
        ) from e


def _resolve_weights(weights: str | os.PathLike, what: str, how_to_get: str) -> str:
    """A weights file: ``weights`` itself, or the single weights file found under a folder."""
    path = Path(weights).expanduser()
    if path.is_file():
        return str(path)
    if path.is_dir():
        found = sorted(p for p in path.rglob("*") if p.suffix in _WEIGHT_SUFFIXES and p.is_file())
        if len(found) == 1:
            return str(found[0])
        if len(found) > 1:
            listed = ", ".join(str(p.relative_to(path)) for p in found)
            raise ValueError(
                f"several {what} weight files under '{path}' ({listed}): pass one of them"
            )
        raise FileNotFoundError(
            f"no {what} weights file ({', '.join('*' + s for s in _WEIGHT_SUFFIXES)}) under "
            f"'{path}'. {how_to_get}"
        )
    raise FileNotFoundError(f"{what} weights not found at '{path}'. {how_to_get}")


def _as_hw(size: int | tuple[int, int], name: str, multiple: int) -> tuple[int, int]:
    hw = (size, size) if isinstance(size, int) else tuple(size)
    if len(hw) != 2 or any(not isinstance(s, int) or s < multiple or s % multiple for s in hw):
        raise ValueError(
            f"{name} must be a positive multiple of the patch size {multiple} (an int or "
            f"(height, width)), got {size!r}"
        )
    return hw


class _ViTPatchEncoder(PatchEncoder):
    """Shared preprocessing and token reshaping of the frozen ViT patch encoders."""

    def __init__(
        self,
        *,
        patch_size: int,
        image_size: tuple[int, int] | None,
        mean: tuple[float, ...],
        std: tuple[float, ...],
        interpolation: str,
    ) -> None:
        super().__init__()
        self.patch_size = patch_size
        self.image_size = image_size
        self.interpolation = "bicubic" if interpolation == "bicubic" else "bilinear"
        self.register_buffer("mean", torch.tensor(mean).view(3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(std).view(3, 1, 1), persistent=False)
        self.pretrained = False

    @property
    @abc.abstractmethod
    def trunk(self) -> nn.Module:
        """The timm ViT whose ``forward_features`` gives the tokens."""

    def _freeze(self) -> None:
        for child in self.children():
            child.requires_grad_(False).eval()

    def train(self, mode: bool = True) -> _ViTPatchEncoder:
        """The frozen model stays in eval mode."""
        super().train(mode)
        for child in self.children():
            child.eval()
        return self

    def patch_grid(self, height: int, width: int) -> tuple[int, int]:
        """The token grid: ``image_size // patch_size`` (or the input size's, when ``None``)."""
        if self.image_size is not None:
            return self.image_size[0] // self.patch_size, self.image_size[1] // self.patch_size
        return max(1, round(height / self.patch_size)), max(1, round(width / self.patch_size))

    def _preprocess(self, rgb: Tensor, grid: tuple[int, int]) -> Tensor:
        dtype = next(self.trunk.parameters()).dtype
        x = rgb.reshape(-1, *rgb.shape[-3:]).permute(0, 3, 1, 2)
        x = x.to(device=self.mean.device, dtype=dtype)
        if rgb.dtype == torch.uint8:
            x = x / 255.0
        size = (grid[0] * self.patch_size, grid[1] * self.patch_size)
        if tuple(x.shape[-2:]) != size:
            x = F.interpolate(
                x, size=size, mode=self.interpolation, align_corners=False, antialias=True
            ).clamp(0.0, 1.0)
        return (x - self.mean.to(dtype)) / self.std.to(dtype)

    def _tokens(self, x: Tensor) -> Tensor:
        """``[N, 3, h * p, w * p]`` -> ``[N, h * w, C]`` patch tokens (prefix tokens removed)."""
        tokens = self.trunk.forward_features(x)
        return tokens[:, getattr(self.trunk, "num_prefix_tokens", 1) :]

    @torch.no_grad()
    def forward(
        self, rgb: Tensor, segmentation: Tensor | None = None, pixel_mask: Tensor | None = None
    ) -> Tensor:
        """Patch tokens ``[..., h, w, k]`` of ``rgb`` ``[..., H, W, 3]`` (``segmentation`` unused;
        a ``pixel_mask`` is refused: a token mixes all of its patch's pixels).

        The image is resized (antialiased, the model's interpolation) to ``(h * p, w * p)`` with
        ``(h, w) = patch_grid(H, W)`` and normalised with the model's mean and std; token
        ``(i, j)`` covers the cell ``(i, j)`` of :func:`sbp_rl.geometry.patch_centres`. The
        tokens are not normalised.
        """
        self._check_inputs(rgb, segmentation, pixel_mask)
        grid = self.patch_grid(rgb.shape[-3], rgb.shape[-2])
        tokens = self._tokens(self._preprocess(rgb, grid))
        return tokens.reshape(*rgb.shape[:-3], *grid, tokens.shape[-1])


class DINOv2PatchEncoder(_ViTPatchEncoder):
    """Frozen DINOv2 patch tokens from timm (``vit_small_patch14_dinov2`` and its family).

    The trunk is built with ``dynamic_img_size=True``, so any multiple of the 14-pixel patch is
    accepted without resampling the checkpoint's position embeddings. Images are resized to
    ``image_size`` (bicubic, antialiased) and normalised with the ImageNet mean and std.

    The constructor builds the architecture with random weights and reads no file; load real
    weights with :meth:`from_pretrained` or :meth:`load_weights`.

    Args:
        model_name (str): a timm DINOv2 model. Defaults to ``"vit_small_patch14_dinov2"``
            (ViT-S/14, 384-d tokens).
        image_size (int or tuple of int, optional): network input ``(height, width)``, a
            multiple of 14; ``None`` resizes each image to the nearest multiple of its own size.
            Defaults to ``224`` (a 16 x 16 grid).
        model_kwargs (dict, optional): extra ``timm.create_model`` arguments (e.g. ``depth=2,
            embed_dim=64, num_heads=2`` for a tiny test model).
        device (torch.device, optional): device of the trunk.
        dtype (torch.dtype, optional): dtype of the trunk (e.g. ``torch.float16`` on a GPU).

    Raises:
        ImportError: timm (the ``vision`` extra) is not installed.

    Examples:
        >>> try:  # no weights here: the error names the path and how to get them
        ...     DINOv2PatchEncoder.from_pretrained("/nonexistent/dinov2.safetensors")
        ... except FileNotFoundError as e:
        ...     print(str(e).split(". ")[0])
        DINOv2 weights not found at '/nonexistent/dinov2.safetensors'
    """

    def __init__(
        self,
        model_name: str = "vit_small_patch14_dinov2",
        *,
        image_size: int | tuple[int, int] | None = 224,
        model_kwargs: dict[str, Any] | None = None,
        device: torch.device | str | None = None,
        dtype: torch.dtype | None = None,
    ) -> None:
        model_kwargs = dict(model_kwargs or {})
        trunk = self._create(model_name, model_kwargs, None)
        patch = int(trunk.patch_embed.patch_size[0])
        cfg = trunk.pretrained_cfg
        super().__init__(
            patch_size=patch,
            image_size=None if image_size is None else _as_hw(image_size, "image_size", patch),
            mean=tuple(cfg.get("mean", (0.485, 0.456, 0.406))),
            std=tuple(cfg.get("std", (0.229, 0.224, 0.225))),
            interpolation=cfg.get("interpolation", "bicubic"),
        )
        self.model_name = model_name
        self.model_kwargs = model_kwargs
        self.backbone = trunk
        self._freeze()
        self.to(device=device, dtype=dtype)

    @property
    def trunk(self) -> nn.Module:
        """The timm DINOv2 ViT."""
        return self.backbone

    @staticmethod
    def _how_to_get(model_name: str) -> str:
        return (
            "Nothing is downloaded at run time: fetch the weights once on a machine with "
            f"internet, e.g. `hf download timm/{model_name}.lvd142m model.safetensors "
            "--local-dir DIR` (or Meta's dinov2_vits14_pretrain.pth from the DINOv2 release), "
            "and pass that file or DIR as weights."
        )

    @staticmethod
    def _create(model_name: str, model_kwargs: dict, weights_file: str | None) -> nn.Module:
        timm = _import_vision("timm", "DINOv2PatchEncoder")
        kwargs = {"num_classes": 0, "dynamic_img_size": True, **model_kwargs}
        if weights_file is None:
            return timm.create_model(model_name, pretrained=False, **kwargs)
        # timm reads the local file (no download) and converts Meta's layout if needed.
        return timm.create_model(
            model_name,
            pretrained=True,
            pretrained_cfg_overlay={"file": weights_file},
            **kwargs,
        )

    @classmethod
    def from_pretrained(
        cls, weights: str | os.PathLike, model_name: str = "vit_small_patch14_dinov2", **kwargs
    ) -> DINOv2PatchEncoder:
        """Build the encoder with the weights in ``weights`` (a file, or a folder holding one).

        Args:
            weights (str or os.PathLike): a checkpoint (``.safetensors``, ``.pth``, ``.pt``,
                ``.bin``) in timm's or Meta's layout, or a folder (e.g. a Hugging Face cache
                snapshot) holding exactly one.
            model_name (str): the timm model. Defaults to ``"vit_small_patch14_dinov2"``.
            **kwargs: the constructor's keyword arguments.

        Raises:
            FileNotFoundError: nothing at ``weights`` (checked before timm is imported); the
                message names the path and how to get the weights.
            ImportError: timm is not installed.
        """
        path = _resolve_weights(weights, "DINOv2", cls._how_to_get(model_name))
        return cls(model_name, **kwargs).load_weights(path)

    def load_weights(self, weights: str | os.PathLike) -> DINOv2PatchEncoder:
        """Load the trunk's weights from ``weights`` (see :meth:`from_pretrained`); returns ``self``."""
        path = _resolve_weights(weights, "DINOv2", self._how_to_get(self.model_name))
        ref = next(self.backbone.parameters())
        trunk = self._create(self.model_name, self.model_kwargs, path)
        self.backbone = trunk.to(device=ref.device, dtype=ref.dtype)
        self._freeze()
        self.pretrained = True
        return self

    @property
    def embed_dim(self) -> int:
        """Token size (384 for ViT-S/14)."""
        return int(self.trunk.num_features)

    @property
    def name(self) -> str:
        """``"dinov2/<model_name>"`` (``"+random-init"`` appended until weights are loaded)."""
        return f"dinov2/{self.model_name}" + ("" if self.pretrained else "+random-init")

    def extra_repr(self) -> str:
        return f"name={self.name!r}, image_size={self.image_size}, embed_dim={self.embed_dim}"


class EVACLIPPatchEncoder(_ViTPatchEncoder):
    """Frozen EVA-CLIP patch tokens from open_clip (``EVA02-L-14`` and its family).

    The vision tower is open_clip's timm EVA trunk; its patch tokens (after the trunk's final
    norm) are mapped by the same head that maps the class token to the CLIP image embedding
    (``project=True``, so patches live in the joint space where :meth:`encode_text` queries
    them), or kept as raw trunk tokens (``project=False``). Images are resized to the model's
    fixed input size (224 for ``EVA02-L-14``: a 16 x 16 grid), bicubic and antialiased, and
    normalised with the CLIP mean and std; the image is not cropped, so the grid covers it all.

    The constructor builds the architecture with random weights and reads no file; load real
    weights with :meth:`from_pretrained` or :meth:`load_weights`.

    Args:
        model_name (str): an open_clip EVA model. Defaults to ``"EVA02-L-14"`` (1024-d trunk,
            768-d CLIP space).
        project (bool): map tokens into the CLIP space. Defaults to ``True``.
        model_kwargs (dict, optional): overrides of the open_clip model config (``embed_dim``,
            ``vision_cfg``, ``text_cfg``), e.g. a tiny test model.
        device (torch.device, optional): device of the model.
        dtype (torch.dtype, optional): dtype of the model.

    Raises:
        ImportError: open_clip or timm (the ``vision`` extra) is not installed.

    Examples:
        >>> try:  # no weights here: the error names the path and how to get them
        ...     EVACLIPPatchEncoder.from_pretrained("/nonexistent/eva")
        ... except FileNotFoundError as e:
        ...     print(str(e).split(". ")[0])
        EVA-CLIP weights not found at '/nonexistent/eva'
    """

    def __init__(
        self,
        model_name: str = "EVA02-L-14",
        *,
        project: bool = True,
        model_kwargs: dict[str, Any] | None = None,
        device: torch.device | str | None = None,
        dtype: torch.dtype | None = None,
    ) -> None:
        open_clip = _import_vision("open_clip", type(self).__name__)
        _import_vision("timm", type(self).__name__)
        clip = open_clip.create_model(model_name, pretrained=None, **dict(model_kwargs or {}))
        trunk = getattr(clip.visual, "trunk", None)
        if trunk is None:
            raise ValueError(
                f"{model_name!r} has no timm trunk (clip.visual.trunk): use an open_clip EVA "
                "model such as 'EVA02-L-14'"
            )
        cfg = open_clip.get_model_preprocess_cfg(clip)
        super().__init__(
            patch_size=int(trunk.patch_embed.patch_size[0]),
            image_size=tuple(int(s) for s in cfg["size"]),
            mean=tuple(cfg["mean"]),
            std=tuple(cfg["std"]),
            interpolation=cfg.get("interpolation", "bicubic"),
        )
        self.clip = clip
        self.model_name = model_name
        self.project = project
        self._tokenizer = open_clip.get_tokenizer(model_name)
        with torch.no_grad():  # the CLIP embedding size, read off the head itself
            probe = torch.zeros(1, 1, int(trunk.num_features))
            self._clip_dim = int(self._project(probe).shape[-1])
        self._freeze()
        self.to(device=device, dtype=dtype)

    @property
    def trunk(self) -> nn.Module:
        """The timm EVA trunk of the CLIP vision tower."""
        return self.clip.visual.trunk

    @staticmethod
    def _how_to_get(model_name: str) -> str:
        return (
            "Nothing is downloaded at run time: fetch the weights once on a machine with "
            "internet, e.g. for EVA02-L-14 `hf download "
            "timm/eva02_large_patch14_clip_224.merged2b_s4b_b131k open_clip_pytorch_model.bin "
            f"--local-dir DIR` (open_clip's '{model_name}' checkpoint), and pass that file or DIR "
            "as weights."
        )

    @classmethod
    def from_pretrained(
        cls, weights: str | os.PathLike, model_name: str = "EVA02-L-14", **kwargs
    ) -> EVACLIPPatchEncoder:
        """Build the encoder with the open_clip checkpoint in ``weights`` (a file or a folder).

        Args:
            weights (str or os.PathLike): an open_clip checkpoint (``.bin``, ``.pt``,
                ``.safetensors``) or a folder holding exactly one.
            model_name (str): the open_clip model. Defaults to ``"EVA02-L-14"``.
            **kwargs: the constructor's keyword arguments.

        Raises:
            FileNotFoundError: nothing at ``weights`` (checked before open_clip is imported);
                the message names the path and how to get the weights.
            ImportError: open_clip or timm is not installed.
        """
        path = _resolve_weights(weights, "EVA-CLIP", cls._how_to_get(model_name))
        return cls(model_name, **kwargs).load_weights(path)

    def load_weights(self, weights: str | os.PathLike) -> EVACLIPPatchEncoder:
        """Load the whole CLIP model's weights from ``weights``; returns ``self``."""
        path = _resolve_weights(weights, "EVA-CLIP", self._how_to_get(self.model_name))
        open_clip = _import_vision("open_clip", type(self).__name__)
        open_clip.load_checkpoint(self.clip, path, strict=True)
        self._freeze()
        self.pretrained = True
        return self

    @property
    def embed_dim(self) -> int:
        """Token size: the CLIP embedding size when projecting (768 for EVA02-L-14), else the
        trunk width (1024)."""
        return self._clip_dim if self.project else int(self.trunk.num_features)

    @property
    def name(self) -> str:
        """``"eva-clip/<model_name>"`` (``"/trunk"`` without projection; ``"+random-init"``
        until weights are loaded)."""
        name = f"eva-clip/{self.model_name}" + ("" if self.project else "/trunk")
        return name + ("" if self.pretrained else "+random-init")

    def _project(self, tokens: Tensor) -> Tensor:
        # The class token's path to the image embedding: trunk fc_norm and head (the projection
        # when open_clip's timm_proj is None), then the tower's own head (when it is not).
        return self.clip.visual.head(self.trunk.head(self.trunk.fc_norm(tokens)))

    def _tokens(self, x: Tensor) -> Tensor:
        tokens = super()._tokens(x)
        return self._project(tokens) if self.project else tokens

    @torch.no_grad()
    def encode_text(self, texts: list[str]) -> Tensor:
        """L2-normalised CLIP text embeddings ``[n, embed_dim]`` (needs ``project=True``)."""
        if not self.project:
            raise ValueError("encode_text needs project=True: trunk tokens are not in CLIP space")
        device = self.mean.device
        emb = self.clip.encode_text(self._tokenizer(list(texts)).to(device))
        return F.normalize(emb.float(), dim=-1)

    def extra_repr(self) -> str:
        return f"name={self.name!r}, image_size={self.image_size}, embed_dim={self.embed_dim}"
