"""TorchRL transforms: online latent mapping and what it composes with."""

from sbp_rl.transforms._mapping import LatentMapTransform

__all__ = ["LatentMapTransform"]
