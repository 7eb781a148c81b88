"""Encoders of what the robot sees and is told: patch encoders (``patch``: the interface and the
oracle; ``vit_patch``: DINOv2, EVA-CLIP), image encoders (``image``) and text (``text``)."""
