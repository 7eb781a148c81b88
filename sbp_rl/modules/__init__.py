"""TensorDict-ready neural modules: the latent map, encoders, aggregators, fusion and policy heads.

Plain tensor modules (usable without TensorDict) come with small factories that give them keys.
Names load on first use, so ``import sbp_rl.modules.hash_grid`` (the offline pipeline's way in)
does not pull in torchrl.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "ACTLoss": "sbp_rl.modules.act",
    "ACTPolicy": "sbp_rl.modules.act",
    "chunk_step_weights": "sbp_rl.modules.act",
    "TemporalEnsemble": "sbp_rl.modules.act",
    "PointNetAggregator": "sbp_rl.modules.aggregators",
    "PointSet": "sbp_rl.modules.aggregators",
    "AttentionPool": "sbp_rl.modules.attention_pool",
    "cosine_loss": "sbp_rl.modules.decoder",
    "LatentDecoder": "sbp_rl.modules.decoder",
    "SinusoidalEncoding": "sbp_rl.modules.encoding",
    "GatedMapFusion": "sbp_rl.modules.fusion",
    "GridConfig": "sbp_rl.modules.hash_grid",
    "HashGridMap": "sbp_rl.modules.hash_grid",
    "RowPlan": "sbp_rl.modules.hash_grid",
    "SparseMap": "sbp_rl.modules.hash_grid",
    "DINOv2ImageEncoder": "sbp_rl.modules.image_encoders",
    "make_image_encoder_module": "sbp_rl.modules.image_encoders",
    "SmallCNN": "sbp_rl.modules.image_encoders",
    "make_map_token_module": "sbp_rl.modules.map_token",
    "InputNorm": "sbp_rl.modules.input_norm",
    "MapBankToken": "sbp_rl.modules.map_bank",
    "MapTokenEncoder": "sbp_rl.modules.map_token",
    "OracleSemanticEncoder": "sbp_rl.modules.patch_encoders",
    "PatchEncoder": "sbp_rl.modules.patch_encoders",
    "make_point_cloud_module": "sbp_rl.modules.point_cloud",
    "PointCloudEncoder": "sbp_rl.modules.point_cloud",
    "farthest_point_sample": "sbp_rl.modules.point_transformer",
    "knn_query": "sbp_rl.modules.point_transformer",
    "PointTransformerAggregator": "sbp_rl.modules.point_transformer",
    "make_ppo_actor": "sbp_rl.modules.ppo_heads",
    "make_ppo_actor_critic": "sbp_rl.modules.ppo_heads",
    "make_ppo_critic": "sbp_rl.modules.ppo_heads",
    "RoPE3D": "sbp_rl.modules.rope3d",
    "RoPETransformerEncoder": "sbp_rl.modules.rope3d",
    "RoPETransformerEncoderLayer": "sbp_rl.modules.rope3d",
    "RowSparseAdam": "sbp_rl.modules.row_adam",
    "CommandEmbedding": "sbp_rl.modules.task_embedding",
    "make_task_embedding_module": "sbp_rl.modules.task_embedding",
    "TaskEmbedding": "sbp_rl.modules.task_embedding",
    "TextEncoder": "sbp_rl.modules.text",
    "make_uplift_module": "sbp_rl.modules.uplift",
    "UpliftedPatchTokens": "sbp_rl.modules.uplift",
    "DINOv2PatchEncoder": "sbp_rl.modules.vit_patch_encoders",
    "EVACLIPPatchEncoder": "sbp_rl.modules.vit_patch_encoders",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return __all__
