"""Typed schemas of the recipes' configs (Hydra structured configs).

Each recipe's ``config.yaml`` starts from its schema here (``defaults: [<recipe>_schema,
_self_]``): the schema gives every key its type, the YAML its value and its comment. A value of
the wrong type then fails when the config is composed, naming the key, before any env or model
is built::

    $ python recipes/ppo/ppo.py loss.gamma=high
    Error merging override loss.gamma=high
    Value 'high' of type 'str' could not be converted to Float
        full_key: loss.gamma

So does a key the schema does not know (a typo), and a key the YAML leaves out (every field is
``MISSING`` here: the schema holds no second copy of the defaults). Ranges and rules between keys
(a discount in [0, 1], a grid's bounds, a CUDA device on a CPU machine) are each recipe's
``check_config``, which runs next, still before any work.

Examples:
    >>> from omegaconf import OmegaConf
    >>> schema = OmegaConf.structured(CheckpointSchema)
    >>> cfg = OmegaConf.merge(schema, {"dir": "ckpt", "interval": 1, "keep": 2, "resume": False})
    >>> try:
    ...     OmegaConf.merge(cfg, {"keep": "two"})
    ... except Exception as err:
    ...     print(type(err).__name__, err.full_key)
    ValidationError keep
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from omegaconf import MISSING

__all__ = [
    "BCSchema",
    "BuildMapsSchema",
    "CollectDemosSchema",
    "EvaluateSchema",
    "PPOSchema",
    "QuickstartSchema",
    "SCHEMAS",
    "register_schemas",
]

# A key that is null by default and may be set to a mapping is typed ``Any``: Hydra cannot
# override a null ``dict | None`` (or ``<dataclass> | None``) node with a mapping (an
# AttributeError inside the merge, hydra-core 1.3), so its check stays in check_config.


def _group(cls: type) -> Any:
    return field(default_factory=cls)


# ------------------------------------------------------------------------------------------------
# Groups shared by the recipes
# ------------------------------------------------------------------------------------------------


@dataclass
class EnvSchema:
    """``env``: the ManiSkill task of a PPO or BC run."""

    env_id: str = MISSING
    num_envs: int = MISSING
    obs_mode: str = MISSING
    control_mode: str | None = MISSING
    reward_mode: str = MISSING
    sim_backend: str = MISSING
    max_episode_steps: int | None = MISSING
    camera_size: int = MISSING
    split: str | None = MISSING
    kwargs: dict[str, Any] = MISSING


@dataclass
class GridGeometrySchema:
    """A grid's box, levels and latent width (the quickstart's ``maps.grid``)."""

    bounds_min: list[float] = MISSING
    bounds_max: list[float] = MISSING
    resolutions: list[float] = MISSING
    features_per_level: int = MISSING


@dataclass
class GridSchema(GridGeometrySchema):
    """``mapping.grid``: the map geometry (:class:`~sbp_rl.modules.latent_map.grid_config.GridConfig`)."""

    hashed: bool = MISSING
    table_size: int | None = MISSING
    spatial_hash: str = MISSING


@dataclass
class DecoderSchema:
    """``mapping.decoder``: the frozen decoder shared by the map and the policy's map token."""

    path: str | None = MISSING
    seed: int = MISSING
    hidden_dim: int = MISSING
    num_layers: int = MISSING


@dataclass
class ImageSchema:
    type: str = MISSING
    out_dim: int = MISSING
    channels: list[int] = MISSING
    pool_size: int = MISSING
    hidden_dim: int = MISSING
    image_size: int | None = MISSING


@dataclass
class TaskEmbeddingSchema:
    dim: int = MISSING
    num_tasks: int = MISSING
    key: str = MISSING


@dataclass
class PointNetSchema:
    hidden_dims: list[int] = MISSING
    out_dim: int = MISSING


@dataclass
class PointTransformerSchema:
    dims: list[int] = MISSING
    num_samples: list[int] = MISSING
    num_neighbors: int = MISSING


@dataclass
class SemanticHeadsSchema:
    """The map token's semantic heads (``MapTokenEncoder``'s centroids), wherever a config sets them."""

    normalize: bool = MISSING
    centroids: int = MISSING
    centroid_scale: float = MISSING
    learn_queries: bool = MISSING
    queries: list[str] = MISSING
    centroid_lattice: Any = MISSING  # null or {spacing, heights}: see the note above
    centroid_origin: str | None = MISSING
    centroid_first: str | None = MISSING


@dataclass
class MapTokenSchema(SemanticHeadsSchema):
    """``model.map_token`` of BC: the paper's token, and the semantic heads."""

    dim: int = MISSING
    aggregator: str = MISSING
    pointnet: PointNetSchema = _group(PointNetSchema)
    point_transformer: PointTransformerSchema = _group(PointTransformerSchema)
    num_heads: int = MISSING


@dataclass
class LoggerSchema:
    backend: str | None = MISSING
    exp_name: str = MISSING
    project: str = MISSING
    group: str = MISSING
    offline: bool = MISSING


@dataclass
class CheckpointSchema:
    dir: str = MISSING
    interval: int = MISSING
    keep: int = MISSING
    resume: bool = MISSING


# ------------------------------------------------------------------------------------------------
# recipes/ppo
# ------------------------------------------------------------------------------------------------


@dataclass
class PPOMappingEncoderSchema:
    type: str = MISSING
    patch_size: int = MISSING
    pooling: str = MISSING
    strides: list[int] = MISSING
    image_size: int | None = MISSING


@dataclass
class PPOMappingSchema:
    mode: str = MISSING
    map_dir: str | None = MISSING
    map_file: str = MISSING
    scene_ids: Any | None = MISSING
    update_every: int = MISSING
    steps_per_update: int = MISSING
    update_delay: int = MISSING
    lr: float = MISSING
    pause_while_grasped: bool = MISSING
    clear_free_space: bool = MISSING
    grid: GridSchema = _group(GridSchema)
    encoder: PPOMappingEncoderSchema = _group(PPOMappingEncoderSchema)
    decoder: DecoderSchema = _group(DecoderSchema)


@dataclass
class PPOMapTokenSchema(MapTokenSchema):
    """``model.map_token`` of PPO: BC's, and the gate."""

    gate_bias: float = MISSING


@dataclass
class PPOModelSchema:
    use_image: bool = MISSING
    camera: str | None = MISSING
    image: ImageSchema = _group(ImageSchema)
    state_keys: list[str] | None = MISSING
    task_embedding: TaskEmbeddingSchema = _group(TaskEmbeddingSchema)
    map_token: PPOMapTokenSchema = _group(PPOMapTokenSchema)
    hidden_dim: int = MISSING
    num_layers: int = MISSING
    distribution: str = MISSING
    normalize_state: bool = MISSING
    state_norm_steps: int = MISSING
    init_scale: float = MISSING


@dataclass
class CurriculumSchema:
    stage: int = MISSING
    init_from: str | None = MISSING


@dataclass
class RaySchema:
    address: str | None = MISSING
    num_cpus: float = MISSING
    num_gpus: float = MISSING
    sync: bool = MISSING
    object_store_memory: int | None = MISSING


@dataclass
class CollectorSchema:
    backend: str = MISSING
    num_workers: int = MISSING
    ray: RaySchema = _group(RaySchema)
    frames_per_batch: int = MISSING
    total_frames: int = MISSING
    reseed_each_batch: bool = MISSING
    device: str | None = MISSING


@dataclass
class PPOLossSchema:
    gamma: float = MISSING
    gae_lambda: float = MISSING
    clip_epsilon: float = MISSING
    anneal_clip_epsilon: bool = MISSING
    ppo_epochs: int = MISSING
    mini_batch_size: int = MISSING
    critic_coeff: float = MISSING
    entropy_coeff: float = MISSING
    loss_critic_type: str = MISSING
    normalize_advantage: bool = MISSING


@dataclass
class PPOOptimSchema:
    lr: float = MISSING
    eps: float = MISSING
    weight_decay: float = MISSING
    anneal_lr: bool = MISSING
    max_grad_norm: float = MISSING
    device: str | None = MISSING


@dataclass
class EvalSchema:
    """``eval``: what PPO and BC evaluations share."""

    at_end: bool = MISSING
    seeds: list[int] = MISSING
    episodes_per_seed: int = MISSING
    max_steps: int = MISSING
    ood_split: str | None = MISSING
    random_baseline: bool = MISSING
    video: bool = MISSING
    video_episodes: int = MISSING
    checkpoint: str | None = MISSING


@dataclass
class PPOEvalSchema(EvalSchema):
    interval_frames: int = MISSING
    policy: str = MISSING
    follower_gain: float = MISSING


@dataclass
class PPOLoggerSchema(LoggerSchema):
    progress_bar: bool = MISSING


@dataclass
class CompileSchema:
    compile: bool = MISSING
    mode: str | None = MISSING


@dataclass
class PPOSchema:
    """``recipes/ppo``."""

    seed: int = MISSING
    num_threads: int | None = MISSING
    env: EnvSchema = _group(EnvSchema)
    mapping: PPOMappingSchema = _group(PPOMappingSchema)
    model: PPOModelSchema = _group(PPOModelSchema)
    curriculum: CurriculumSchema = _group(CurriculumSchema)
    collector: CollectorSchema = _group(CollectorSchema)
    loss: PPOLossSchema = _group(PPOLossSchema)
    optim: PPOOptimSchema = _group(PPOOptimSchema)
    eval: PPOEvalSchema = _group(PPOEvalSchema)
    logger: PPOLoggerSchema = _group(PPOLoggerSchema)
    compile: CompileSchema = _group(CompileSchema)
    checkpoint: CheckpointSchema = _group(CheckpointSchema)


# ------------------------------------------------------------------------------------------------
# recipes/bc
# ------------------------------------------------------------------------------------------------


@dataclass
class DataSchema:
    path: str | None = MISSING
    num_episodes: int | None = MISSING
    batch_size: int = MISSING


@dataclass
class BCMappingEncoderSchema:
    type: str = MISSING
    strides: list[int] = MISSING
    image_size: int | None = MISSING


@dataclass
class BCMappingSchema:
    map_dir: str | None = MISSING
    map_file: str = MISSING
    scene_ids: Any | None = MISSING
    grid: GridSchema = _group(GridSchema)
    encoder: BCMappingEncoderSchema = _group(BCMappingEncoderSchema)
    decoder: DecoderSchema = _group(DecoderSchema)


@dataclass
class PointCloudSchema:
    dim: int = MISSING
    hidden_dims: list[int] = MISSING
    point_dim: int = MISSING
    stride: int = MISSING
    use_rgb: bool = MISSING
    frame: str = MISSING
    far: float | None = MISSING


@dataclass
class UpliftSchema:
    dim: int = MISSING
    far: float | None = MISSING
    min_valid_fraction: float = MISSING
    rope_min_wavelength: float = MISSING
    rope_max_wavelength: float = MISSING


@dataclass
class ACTSchema:
    chunk_size: int = MISSING
    d_model: int = MISSING
    num_heads: int = MISSING
    num_encoder_layers: int = MISSING
    num_decoder_layers: int = MISSING
    dim_feedforward: int = MISSING
    dropout: float = MISSING


@dataclass
class BCModelSchema:
    method: str = MISSING
    camera: str | None = MISSING
    state_keys: list[str] = MISSING
    image: ImageSchema = _group(ImageSchema)
    task_embedding: TaskEmbeddingSchema = _group(TaskEmbeddingSchema)
    map_token: MapTokenSchema = _group(MapTokenSchema)
    point_cloud: PointCloudSchema = _group(PointCloudSchema)
    uplift: UpliftSchema = _group(UpliftSchema)
    act: ACTSchema = _group(ACTSchema)


@dataclass
class BCLossSchema:
    decay: float = MISSING
    beta: float = MISSING


@dataclass
class BCOptimSchema:
    total_steps: int = MISSING
    lr: float = MISSING
    weight_decay: float = MISSING
    max_grad_norm: float = MISSING
    device: str | None = MISSING


@dataclass
class BCEvalSchema(EvalSchema):
    interval_steps: int = MISSING
    temporal_ensemble: bool = MISSING
    ensemble_m: float = MISSING


@dataclass
class BCLoggerSchema(PPOLoggerSchema):
    log_interval: int = MISSING


@dataclass
class BCSchema:
    """``recipes/bc``."""

    seed: int = MISSING
    num_threads: int | None = MISSING
    env: EnvSchema = _group(EnvSchema)
    data: DataSchema = _group(DataSchema)
    mapping: BCMappingSchema = _group(BCMappingSchema)
    model: BCModelSchema = _group(BCModelSchema)
    loss: BCLossSchema = _group(BCLossSchema)
    optim: BCOptimSchema = _group(BCOptimSchema)
    eval: BCEvalSchema = _group(BCEvalSchema)
    logger: BCLoggerSchema = _group(BCLoggerSchema)
    checkpoint: CheckpointSchema = _group(CheckpointSchema)


# ------------------------------------------------------------------------------------------------
# recipes/build_maps
# ------------------------------------------------------------------------------------------------


@dataclass
class ScanEnvSchema:
    task: str = MISSING
    split: str | None = MISSING
    camera: str | None = MISSING
    image_size: int = MISSING
    fov: float | None = MISSING


@dataclass
class ScenesSchema:
    pretrain_ids: list[int] = MISSING
    new_ids: list[int] = MISSING


@dataclass
class ScanSchema:
    num_views: int = MISSING
    held_out_views: int = MISSING
    centre: list[float] = MISSING
    radius: list[float] = MISSING
    elevation_deg: list[float] = MISSING
    azimuth_deg: list[float] = MISSING
    target_jitter: float = MISSING


@dataclass
class DatasetSchema:
    far: float = MISSING
    min_valid_fraction: float = MISSING
    exclude_robot: bool = MISSING
    max_excluded_fraction: float | None = MISSING


@dataclass
class PatchEncoderSchema:
    name: str = MISSING
    patch_size: int = MISSING
    pooling: str = MISSING
    rename: dict[str, str] = MISSING
    strides: list[int] = MISSING
    image_size: int | None = MISSING


@dataclass
class FitGridSchema(GridSchema):
    init_scale: float = MISSING


@dataclass
class FitDecoderSchema:
    load: str | None = MISSING
    hidden_dim: int = MISSING
    num_layers: int = MISSING
    init: str = MISSING


@dataclass
class FitSchema:
    pretrain_steps: int = MISSING
    new_steps: int = MISSING
    batch_size: int = MISSING
    grid_lr: float = MISSING
    decoder_lr: float = MISSING
    device: str | None = MISSING


@dataclass
class QuerySchema:
    objects: list[str] = MISSING
    top_k: int = MISSING
    exemplars: str | None = MISSING
    min_fraction: float = MISSING


@dataclass
class PicturesSchema:
    scene_ids: list[int] | None = MISSING
    viewpoints: list[Any] = (
        MISSING  # [elevation, azimuth] pairs (nested lists take no int for float)
    )
    point_size: float = MISSING
    dpi: int = MISSING


@dataclass
class MapsLoggerSchema(LoggerSchema):
    log_interval: int = MISSING


@dataclass
class MapsOutputSchema:
    maps_dir: str = MISSING
    decoder_file: str = MISSING
    figures_dir: str = MISSING
    summary_file: str = MISSING


@dataclass
class BuildMapsSchema:
    """``recipes/build_maps``."""

    seed: int = MISSING
    threads: int | None = MISSING
    env: ScanEnvSchema = _group(ScanEnvSchema)
    scenes: ScenesSchema = _group(ScenesSchema)
    scan: ScanSchema = _group(ScanSchema)
    dataset: DatasetSchema = _group(DatasetSchema)
    encoder: PatchEncoderSchema = _group(PatchEncoderSchema)
    grid: FitGridSchema = _group(FitGridSchema)
    decoder: FitDecoderSchema = _group(FitDecoderSchema)
    fit: FitSchema = _group(FitSchema)
    query: QuerySchema = _group(QuerySchema)
    pictures: PicturesSchema = _group(PicturesSchema)
    logger: MapsLoggerSchema = _group(MapsLoggerSchema)
    output: MapsOutputSchema = _group(MapsOutputSchema)


# ------------------------------------------------------------------------------------------------
# recipes/collect_demos
# ------------------------------------------------------------------------------------------------


@dataclass
class DemoEnvSchema:
    env_id: str = MISSING
    split: str | None = MISSING
    obs_mode: str = MISSING
    control_mode: str | None = MISSING
    camera_size: int = MISSING
    max_episode_steps: int | None = MISSING
    kwargs: dict[str, Any] = MISSING


@dataclass
class ExpertSchema:
    name: str = MISSING


@dataclass
class EpisodesSchema:
    num_episodes: int = MISSING
    scene_ids: list[int] | None = MISSING
    only_successful: bool = MISSING


@dataclass
class MapFilesSchema:
    map_dir: str | None = MISSING
    map_file: str = MISSING


@dataclass
class DemoOutputSchema:
    path: str = MISSING
    overwrite: bool = MISSING
    record_env_state: bool = MISSING
    summary_file: str = MISSING


@dataclass
class ProgressSchema:
    progress_bar: bool = MISSING


@dataclass
class CollectDemosSchema:
    """``recipes/collect_demos``."""

    seed: int = MISSING
    threads: int | None = MISSING
    env: DemoEnvSchema = _group(DemoEnvSchema)
    expert: ExpertSchema = _group(ExpertSchema)
    episodes: EpisodesSchema = _group(EpisodesSchema)
    mapping: MapFilesSchema = _group(MapFilesSchema)
    output: DemoOutputSchema = _group(DemoOutputSchema)
    logger: ProgressSchema = _group(ProgressSchema)


# ------------------------------------------------------------------------------------------------
# recipes/evaluate
# ------------------------------------------------------------------------------------------------


@dataclass
class MetricsSchema:
    sr: str = MISSING


@dataclass
class TablesOutputSchema:
    tables: str = MISSING
    results: str = MISSING
    figure: str = MISSING
    curves: str = MISSING
    dpi: int = MISSING


@dataclass
class EvaluateSchema:
    """``recipes/evaluate``."""

    runs: list[Any] = MISSING  # paths, or {path, method, task, recipe} mappings
    glob: str | None = MISSING
    reevaluate: bool = MISSING
    eval_overrides: list[str] = MISSING
    python: str | None = MISSING
    metrics: MetricsSchema = _group(MetricsSchema)
    tasks: list[str] | None = MISSING
    decimals: int = MISSING
    output: TablesOutputSchema = _group(TablesOutputSchema)


# ------------------------------------------------------------------------------------------------
# recipes/quickstart
# ------------------------------------------------------------------------------------------------


@dataclass
class JobDecoderSchema:
    hidden_dim: int = MISSING
    num_layers: int = MISSING


@dataclass
class JobMapsSchema:
    encoder: str = MISSING
    pretrain_ids: list[int] = MISSING
    num_views: int = MISSING
    held_out_views: int = MISSING
    image_size: int = MISSING
    pretrain_steps: int = MISSING
    new_steps: int = MISSING
    grid: GridGeometrySchema = _group(GridGeometrySchema)
    decoder: JobDecoderSchema = _group(JobDecoderSchema)
    overrides: list[str] = MISSING


@dataclass
class JobMapTokenSchema(SemanticHeadsSchema):
    dim: int = MISSING
    num_heads: int = MISSING
    pointnet_hidden: list[int] = MISSING
    pointnet_out: int = MISSING
    gate_bias: float = MISSING


@dataclass
class JobPPOSchema:
    control_mode: str = MISSING
    max_episode_steps: int = MISSING
    state_keys: list[str] = MISSING
    privileged_keys: list[str] = MISSING
    normalize_state: bool = MISSING
    task_embedding_dim: int = MISSING
    hidden_dim: int = MISSING
    num_layers: int = MISSING
    init_scale: float = MISSING
    lr: float = MISSING
    gamma: float = MISSING
    frames_per_batch: int = MISSING
    mini_batch_size: int = MISSING
    ppo_epochs: int = MISSING
    num_workers: int = MISSING
    stage1_frames: int = MISSING
    stage2_frames: int = MISSING
    map_token: JobMapTokenSchema = _group(JobMapTokenSchema)
    overrides: list[str] = MISSING


@dataclass
class JobImageSchema:
    use: bool = MISSING
    camera_size: int = MISSING


@dataclass
class JobSplitsSchema:
    val: str = MISSING
    test: str = MISSING


@dataclass
class JobOnlineSchema:
    clear_free_space: bool = MISSING


@dataclass
class JobEvalSchema:
    seeds: list[int] = MISSING
    episodes_per_seed: int = MISSING
    interval_frames: int = MISSING
    random_baseline: bool = MISSING
    sr_metric: str = MISSING
    video: bool = MISSING


@dataclass
class QuickstartSchema:
    """``recipes/quickstart`` (the main job and the RL study)."""

    seed: int = MISSING
    seeds: list[int] = MISSING
    methods: list[str] = MISSING
    python: str | None = MISSING
    jobs: int = MISSING
    task: str = MISSING
    scene_id: int | None = MISSING
    report_dir: str | None = MISSING
    report_only: bool = MISSING
    splits: JobSplitsSchema = _group(JobSplitsSchema)
    maps: JobMapsSchema = _group(JobMapsSchema)
    ppo: JobPPOSchema = _group(JobPPOSchema)
    image: JobImageSchema = _group(JobImageSchema)
    online: JobOnlineSchema = _group(JobOnlineSchema)
    displacement: list[float] = MISSING
    eval: JobEvalSchema = _group(JobEvalSchema)


# ------------------------------------------------------------------------------------------------
# recipes/bc_study
# ------------------------------------------------------------------------------------------------


@dataclass
class StudyEnvSchema:
    control_mode: str = MISSING
    max_episode_steps: int = MISSING
    camera_size: int = MISSING
    kwargs: dict[str, Any] = MISSING


@dataclass
class StudyDemosSchema:
    num_episodes: int = MISSING


@dataclass
class StudyBCSchema:
    preset: str | None = MISSING
    state_keys: list[str] = MISSING
    steps: int = MISSING
    batch_size: int = MISSING
    lr: float = MISSING
    map_token: SemanticHeadsSchema = _group(SemanticHeadsSchema)
    overrides: list[str] = MISSING


@dataclass
class StudyEvalSchema:
    seeds: list[int] = MISSING
    episodes_per_seed: int = MISSING
    interval_steps: int = MISSING
    temporal_ensemble: bool = MISSING
    random_baseline: bool = MISSING
    sr_metric: str = MISSING
    video: bool = MISSING


@dataclass
class BCStudySchema:
    """``recipes/bc_study`` (the BC study)."""

    seed: int = MISSING
    seeds: list[int] = MISSING
    methods: list[str] = MISSING
    python: str | None = MISSING
    jobs: int = MISSING
    task: str = MISSING
    scene_id: int | None = MISSING
    report_dir: str | None = MISSING
    report_only: bool = MISSING
    env: StudyEnvSchema = _group(StudyEnvSchema)
    demos: StudyDemosSchema = _group(StudyDemosSchema)
    maps: JobMapsSchema = _group(JobMapsSchema)
    bc: StudyBCSchema = _group(StudyBCSchema)
    eval: StudyEvalSchema = _group(StudyEvalSchema)


SCHEMAS: dict[str, type] = {
    "bc": BCSchema,
    "bc_study": BCStudySchema,
    "build_maps": BuildMapsSchema,
    "collect_demos": CollectDemosSchema,
    "evaluate": EvaluateSchema,
    "ppo": PPOSchema,
    "quickstart": QuickstartSchema,
}
"""Each recipe's schema, stored in Hydra's ConfigStore as ``<recipe>_schema``."""


def register_schemas() -> None:
    """Store every recipe's schema in Hydra's :class:`~hydra.core.config_store.ConfigStore` as
    ``<recipe>_schema`` (what each ``config.yaml``'s ``defaults`` names); idempotent. A recipe
    calls it before ``@hydra.main`` composes its config, and so does anything composing a
    recipe's config with :func:`hydra.compose`."""
    from hydra.core.config_store import ConfigStore

    store = ConfigStore.instance()
    for recipe, schema in SCHEMAS.items():
        store.store(name=f"{recipe}_schema", node=schema)
