"""TensorDict-ready neural modules: the latent map, encoders, aggregators, fusion and policy heads.

Plain tensor modules (usable without TensorDict) come with small factories that give them keys.
"""

from sbp_rl.modules.act import ACTLoss, ACTPolicy, TemporalEnsemble
from sbp_rl.modules.aggregators import PointNetAggregator, PointSet
from sbp_rl.modules.attention_pool import AttentionPool
from sbp_rl.modules.decoder import LatentDecoder, cosine_loss
from sbp_rl.modules.encoding import SinusoidalEncoding
from sbp_rl.modules.fusion import GatedMapFusion
from sbp_rl.modules.hash_grid import GridConfig, HashGridMap, SparseMap
from sbp_rl.modules.image_encoders import DINOv2ImageEncoder, SmallCNN, make_image_encoder_module
from sbp_rl.modules.map_token import MapTokenEncoder, make_map_token_module
from sbp_rl.modules.patch_encoders import OracleSemanticEncoder, PatchEncoder
from sbp_rl.modules.point_transformer import (
    PointTransformerAggregator,
    farthest_point_sample,
    knn_query,
)
from sbp_rl.modules.ppo_heads import make_ppo_actor, make_ppo_actor_critic, make_ppo_critic
from sbp_rl.modules.row_adam import RowSparseAdam
from sbp_rl.modules.task_embedding import (
    CommandEmbedding,
    TaskEmbedding,
    make_task_embedding_module,
)
from sbp_rl.modules.text import TextEncoder
from sbp_rl.modules.vit_patch_encoders import DINOv2PatchEncoder, EVACLIPPatchEncoder

__all__ = [
    "ACTLoss",
    "ACTPolicy",
    "AttentionPool",
    "CommandEmbedding",
    "DINOv2ImageEncoder",
    "DINOv2PatchEncoder",
    "EVACLIPPatchEncoder",
    "GatedMapFusion",
    "GridConfig",
    "HashGridMap",
    "LatentDecoder",
    "MapTokenEncoder",
    "OracleSemanticEncoder",
    "PatchEncoder",
    "PointNetAggregator",
    "PointSet",
    "PointTransformerAggregator",
    "RowSparseAdam",
    "SinusoidalEncoding",
    "SmallCNN",
    "SparseMap",
    "TaskEmbedding",
    "TemporalEnsemble",
    "TextEncoder",
    "cosine_loss",
    "farthest_point_sample",
    "knn_query",
    "make_image_encoder_module",
    "make_map_token_module",
    "make_ppo_actor",
    "make_ppo_actor_critic",
    "make_ppo_critic",
    "make_task_embedding_module",
]
