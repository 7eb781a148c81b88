"""A PointNet-style encoder of the egocentric point cloud seen by one camera: one token.

The Point Cloud baseline of map-conditioned behaviour cloning: the policy camera's depth frame is
back-projected to 3D points (what the robot sees now, in contrast to a map's whole-scene memory),
each point goes through a shared MLP over its encoded position (and colour), and a masked max
over the points gives the token (PointNet, Qi et al. 2017).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torch import nn

from sbp_rl.geometry import backproject
from sbp_rl.keys import (
    DEPTH,
    EXTRINSIC_CV,
    INTRINSIC_CV,
    POINTCLOUD_EMBEDDING,
    RGB,
    SENSOR_PARAM,
    camera_key,
)
from sbp_rl.modules.encoders.pixels import to_unit_float
from sbp_rl.modules.points.encoding import SinusoidalEncoding
from sbp_rl.modules.points.pointnet import PointNetAggregator

__all__ = ["PointCloudEncoder", "make_point_cloud_module"]


class PointCloudEncoder(nn.Module):
    """Back-project a depth frame, encode every ``stride``-th pixel's point, max-pool one token.

    Points are in the world frame (``frame="world"``, through the camera pose) or the camera's
    OpenCV frame (``frame="camera"``). Pixels without a valid depth (0, beyond ``far``) or outside
    ``bounds`` are dropped from the max; a frame with no valid point gives a zero token.

    Args:
        out_dim (int): token size. Defaults to ``128``.
        hidden_dims (Sequence[int]): widths of the per-point MLP's hidden layers. Defaults to
            ``(64, 128)``.
        point_dim (int): size of the per-point features before the max. Defaults to ``128``.
        stride (int): keep every ``stride``-th pixel along both image axes. Defaults to ``2``.
        use_rgb (bool): append each point's colour to its features. Defaults to ``True``.
        frame (str): ``"world"`` or ``"camera"``. Defaults to ``"world"``.
        far (float, optional): largest depth kept (metres). Defaults to no limit.
        bounds (tuple[Sequence[float], Sequence[float]], optional): ``(min, max)`` corners of the
            box points must lie in (in ``frame``). Defaults to none.
        encoding (SinusoidalEncoding, optional): encoding of the point positions. Defaults to
            ``SinusoidalEncoding(3, num_frequencies=6)``.

    Keyword Args:
        device (torch.device, optional): device of the parameters. Defaults to ``None``.
        dtype (torch.dtype, optional): dtype of the parameters. Defaults to ``None``.

    Examples:
        >>> import torch
        >>> enc = PointCloudEncoder(out_dim=16, hidden_dims=(32,), point_dim=32)
        >>> depth = torch.full((2, 8, 8, 1), 500, dtype=torch.int16)  # 0.5 m
        >>> depth[1] = 0  # no valid pixel: zero token
        >>> K = torch.tensor([[4.0, 0, 4], [0, 4.0, 4], [0, 0, 1]]).expand(2, 3, 3)
        >>> pose = torch.eye(4)[:3].expand(2, 3, 4)
        >>> rgb = torch.zeros(2, 8, 8, 3, dtype=torch.uint8)
        >>> token = enc(depth, K, pose, rgb)
        >>> token.shape, token[1].abs().sum().item()
        (torch.Size([2, 16]), 0.0)
    """

    def __init__(
        self,
        out_dim: int = 128,
        hidden_dims: Sequence[int] = (64, 128),
        point_dim: int = 128,
        stride: int = 2,
        use_rgb: bool = True,
        frame: str = "world",
        far: float | None = None,
        bounds: tuple[Sequence[float], Sequence[float]] | None = None,
        encoding: SinusoidalEncoding | None = None,
        *,
        device: torch.device | str | None = None,
        dtype: torch.dtype | None = None,
    ) -> None:
        super().__init__()
        if frame not in ("world", "camera"):
            raise ValueError(f"frame must be 'world' or 'camera', got {frame!r}.")
        if stride < 1:
            raise ValueError(f"stride must be >= 1, got {stride}.")
        factory = {"device": device, "dtype": dtype}
        self.out_dim = out_dim
        self.stride = stride
        self.use_rgb = use_rgb
        self.frame = frame
        self.far = far
        self.bounds = None if bounds is None else (list(bounds[0]), list(bounds[1]))
        self.points = PointNetAggregator(
            3 if use_rgb else 1, point_dim, hidden_dims, encoding, **factory
        )
        self.head = nn.Sequential(
            nn.Linear(point_dim, out_dim, **factory), nn.LayerNorm(out_dim, **factory)
        )

    def get_out_dim(self) -> int:
        """Size of the token."""
        return self.out_dim

    def point_cloud(
        self, depth: torch.Tensor, intrinsic_cv: torch.Tensor, extrinsic_cv: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The kept points ``[..., P, 3]`` and their validity ``[..., P]`` (``P`` subsampled pixels)."""
        if self.frame == "camera":
            extrinsic_cv = torch.eye(4, dtype=intrinsic_cv.dtype, device=depth.device)[:3]
        bounds = {}
        if self.bounds is not None:
            bounds = {"bounds_min": self.bounds[0], "bounds_max": self.bounds[1]}
        out = backproject(depth, intrinsic_cv, extrinsic_cv=extrinsic_cv, far=self.far, **bounds)
        s = self.stride
        points = out.points[..., ::s, ::s, :].flatten(-3, -2)
        return points, out.valid[..., ::s, ::s].flatten(-2)

    def forward(
        self,
        depth: torch.Tensor,
        intrinsic_cv: torch.Tensor,
        extrinsic_cv: torch.Tensor,
        rgb: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """The token ``[..., out_dim]`` of one camera frame.

        Args:
            depth (torch.Tensor): ``[..., H, W, 1]`` depth (integer: millimetres, as ManiSkill).
            intrinsic_cv (torch.Tensor): ``[..., 3, 3]`` intrinsics.
            extrinsic_cv (torch.Tensor): ``[..., 3, 4]`` world -> camera pose (OpenCV).
            rgb (torch.Tensor, optional): ``[..., H, W, 3]`` colours (uint8, or float in
                ``[0, 1]``); needed with ``use_rgb``.

        Returns:
            torch.Tensor: ``[..., out_dim]``, zero for a frame without a valid point.
        """
        points, valid = self.point_cloud(depth, intrinsic_cv, extrinsic_cv)
        dtype = self.head[0].weight.dtype
        points = points.to(dtype)
        if self.use_rgb:
            if rgb is None or rgb.shape[:-1] != depth.shape[:-1] or rgb.shape[-1] != 3:
                raise ValueError(
                    f"PointCloudEncoder(use_rgb=True) needs rgb [..., H, W, 3] like depth "
                    f"{list(depth.shape)}, got {None if rgb is None else list(rgb.shape)}."
                )
            colours = rgb[..., :: self.stride, :: self.stride, :].flatten(-3, -2)
            features = to_unit_float(colours, dtype)
        else:  # position only: the aggregator's feature input is a constant 1
            features = torch.ones(*points.shape[:-1], 1, dtype=dtype, device=points.device)
        per_point = self.points(points, features, valid).features
        pooled = per_point.masked_fill(~valid.unsqueeze(-1), float("-inf")).amax(dim=-2)
        any_valid = valid.any(-1, keepdim=True)
        pooled = torch.where(any_valid, pooled, torch.zeros((), dtype=dtype, device=pooled.device))
        return self.head(pooled) * any_valid.to(dtype)


def make_point_cloud_module(
    encoder: PointCloudEncoder,
    camera: str = "base_camera",
    *,
    out_key: NestedKey = POINTCLOUD_EMBEDDING,
) -> TensorDictModule:
    """Wrap a :class:`PointCloudEncoder` as a TensorDictModule reading one camera's frame.

    Reads ``("sensor_data", camera, "depth")``, ``("sensor_param", camera, "intrinsic_cv")``,
    ``("sensor_param", camera, "extrinsic_cv")`` and, with ``use_rgb``,
    ``("sensor_data", camera, "rgb")``.

    Args:
        encoder (PointCloudEncoder): the encoder.
        camera (str): ManiSkill camera name. Defaults to ``"base_camera"``.

    Keyword Args:
        out_key (NestedKey): where the token goes. Defaults to ``("pointcloud", "embedding")``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> module = make_point_cloud_module(PointCloudEncoder(8, (16,), 16, use_rgb=False), "hand")
        >>> td = TensorDict({
        ...     "sensor_data": {"hand": {"depth": torch.full((3, 8, 8, 1), 400, dtype=torch.int16)}},
        ...     "sensor_param": {"hand": {"intrinsic_cv": torch.eye(3).expand(3, 3, 3),
        ...                               "extrinsic_cv": torch.eye(4)[:3].expand(3, 3, 4)}}}, [3])
        >>> module(td)["pointcloud", "embedding"].shape
        torch.Size([3, 8])
    """
    in_keys = [
        camera_key(camera, DEPTH),
        camera_key(camera, INTRINSIC_CV, SENSOR_PARAM),
        camera_key(camera, EXTRINSIC_CV, SENSOR_PARAM),
    ]
    if encoder.use_rgb:
        in_keys.append(camera_key(camera, RGB))
    return TensorDictModule(encoder, in_keys=in_keys, out_keys=[out_key])
