"""sbp-rl: persistent 3D latent maps for robot policies, as TorchRL components."""

__version__ = "0.1.0"
