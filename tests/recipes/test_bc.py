"""The BC recipe end to end through Hydra: Map-BC and the baselines, exact resume, eval-only, DDP.

Demonstrations are recorded with ManiSkill's ``RecordEpisode`` around ``SequentialPickPlace-v1``
(random actions, 32-pixel wrist camera, the sbp-rl fields ``scene_id`` / ``split`` / ``map_file``
added to the JSON), and the maps are tiny one-level grids written with ``sbp_rl.mapping.map_file``.
Recipe runs are subprocesses with tiny overrides (TorchRL's recipe smoke-test pattern).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.errors import ConfigCompositionException
from omegaconf import OmegaConf

from sbp_rl.checkpoint import latest_checkpoint, load_checkpoint
from sbp_rl.errors import ConfigError
from sbp_rl.mapping.config import grid_config
from sbp_rl.modules.latent_map.hash_grid import HashGridMap
from sbp_rl.train.bc_data import load_demos
from sbp_rl.train.bc_policy import load_map_bank, make_bc_policy
from tests.recipes import recipe_helpers
from tests.recipes.recipe_helpers import (
    TINY_MAPPING,
    compose_config,
    recipe_dir,
    run_script,
    write_scene_maps,
)

pytestmark = pytest.mark.maniskill

RECIPE_DIR = recipe_dir("bc")
STEPS = 8
"""Steps of each recorded episode."""

TINY = [
    *TINY_MAPPING,
    "env.camera_size=32",
    f"env.max_episode_steps={STEPS}",
    "model.image.out_dim=16",
    "model.image.channels=[8,8]",
    "model.task_embedding.dim=4",
    "model.map_token.dim=8",
    "model.map_token.point_transformer.dims=[8,16]",
    "model.map_token.point_transformer.num_samples=[16,8]",
    "model.map_token.num_heads=2",
    "model.point_cloud.dim=8",
    "model.point_cloud.hidden_dims=[16]",
    "model.point_cloud.point_dim=16",
    "model.uplift.dim=16",
    "model.act.chunk_size=4",
    "model.act.d_model=24",
    "model.act.num_heads=2",
    "model.act.num_encoder_layers=1",
    "model.act.num_decoder_layers=1",
    "model.act.dim_feedforward=32",
    "data.batch_size=8",
    "optim.total_steps=4",
    "checkpoint.interval=2",
    "checkpoint.keep=3",
    "logger.log_interval=1",
    "logger.progress_bar=false",
    "eval.at_end=false",
    "eval.seeds=[1]",
    "eval.episodes_per_seed=1",
    f"eval.max_steps={STEPS}",
]
"""Overrides that make a run take seconds: 4 steps of 8 samples, a one-layer ACT."""


def load_utils():
    return recipe_helpers.load_utils("bc")


def tiny_cfg(demos, *overrides: str):
    return compose_config("bc", [*TINY, *demos.overrides, *overrides])


class Demos:
    def __init__(self, root: Path) -> None:
        self.root = root
        self.h5 = root / "demos.h5"
        self.maps = root / "maps"
        self.overrides = [f"data.path={self.h5}", f"mapping.map_dir={self.maps}"]


def _record(root: Path) -> None:
    import gymnasium as gym
    from mani_skill.utils.wrappers.record import RecordEpisode

    import sbp_rl.envs.tasks  # noqa: F401  (registers the task)

    env = gym.make(
        "SequentialPickPlace-v1",
        obs_mode="rgb+depth+segmentation",
        control_mode="pd_joint_pos",
        sim_backend="cpu",
        sensor_configs={"width": 32, "height": 32},
        max_episode_steps=STEPS,
        split="train",
    )
    env = RecordEpisode(env, str(root), trajectory_name="demos", save_video=False)
    env.action_space.seed(0)
    for scene in (0, 1):
        env.reset(seed=scene, options={"scene_id": scene})
        for _ in range(STEPS):
            env.step(env.action_space.sample())
    env.close()
    meta = json.loads((root / "demos.json").read_text())
    for ep in meta["episodes"]:  # the fields sbp-rl's demonstration collector adds
        ep["scene_id"] = ep["reset_kwargs"]["options"]["scene_id"]
        ep["split"] = "train"
        ep["map_file"] = f"train/scene_{ep['scene_id']:03d}.pt"
    (root / "demos.json").write_text(json.dumps(meta))


def write_maps(cfg, folder: Path) -> None:
    """A small map per scene of both splits, a few observed vertices each (more in odd scenes)."""
    lo, size = torch.tensor([-0.4, -0.5, 0.0]), torch.tensor([0.8, 1.0, 0.4])

    def fill(grid, split, scene):
        gen = torch.Generator().manual_seed(1000 * (split == "ood") + scene)
        grid.table.data.uniform_(-1, 1, generator=gen)
        grid.mark_observed(torch.rand(4 + 6 * (scene % 2), 3, generator=gen) * size + lo)

    write_scene_maps(cfg, folder, fill)


@pytest.fixture(scope="module")
def demos(tmp_path_factory) -> Demos:
    d = Demos(tmp_path_factory.mktemp("bc_demos"))
    _record(d.root)
    write_maps(tiny_cfg(d), d.maps)
    return d


def run_recipe(demos, run_dir: Path, *overrides: str, torchrun: bool = False, check: bool = True):
    launcher = []
    if torchrun:
        launcher += ["-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2"]
    overrides = (*TINY, *demos.overrides, *overrides)
    env = {"OMP_NUM_THREADS": "1"}
    return run_script("bc", run_dir, overrides, launcher=launcher, env=env, check=check)


def csv_rows(run_dir: Path, metric: str) -> list[str]:
    return recipe_helpers.csv_rows(run_dir, "bc_logging", metric)


@pytest.fixture(scope="module")
def map_bc_run(demos, tmp_path_factory) -> Path:
    run_dir = tmp_path_factory.mktemp("map_bc")
    run_recipe(demos, run_dir)
    return run_dir


def test_map_bc_run_writes_config_logs_and_checkpoints(map_bc_run):
    ckpts = sorted(p.name for p in (map_bc_run / "checkpoints").iterdir())
    assert ckpts == ["checkpoint_000000002.pt", "checkpoint_000000004.pt"]
    state = load_checkpoint(latest_checkpoint(map_bc_run / "checkpoints"))
    assert state["step"] == 4 and state["final"] and state["config"]["model"]["method"] == "map_bc"
    assert any(k.startswith("map_token.") for k in state["model"])
    assert "map_token.latent" not in state["model"]  # the maps come from map_dir, not checkpoints
    assert state["dims"] == {"action": 8, "proprio": 18} and state["camera"] == "hand_camera"
    assert (map_bc_run / ".hydra" / "config.yaml").is_file()
    assert [r.split(",")[0] for r in csv_rows(map_bc_run, "train/loss_act")] == ["1", "2", "3", "4"]
    assert len(csv_rows(map_bc_run, "time/steps_per_s")) == 4


def test_resume_continues_identically(demos, map_bc_run, tmp_path):
    run_dir = tmp_path / "run"
    run_recipe(demos, run_dir, "optim.total_steps=2")  # an interrupted run
    assert load_checkpoint(latest_checkpoint(run_dir / "checkpoints"))["step"] == 2
    run_recipe(demos, run_dir, "checkpoint.resume=true")
    resumed = load_checkpoint(latest_checkpoint(run_dir / "checkpoints"))
    reference = load_checkpoint(map_bc_run / "checkpoints" / "checkpoint_000000004.pt")
    assert resumed["step"] == 4
    for key, value in reference["model"].items():
        torch.testing.assert_close(resumed["model"][key], value, rtol=0, atol=0, msg=key)
    for key, value in reference["optimizer"]["state"].items():
        torch.testing.assert_close(resumed["optimizer"]["state"][key], value, rtol=0, atol=0)
    assert csv_rows(run_dir, "train/loss_act") == csv_rows(map_bc_run, "train/loss_act")
    # a refused resume (another seed) leaves the run's record alone
    record = {p.name: p.read_bytes() for p in (run_dir / ".hydra").iterdir()}
    refused = run_recipe(demos, run_dir, "checkpoint.resume=true", "seed=7", check=False)
    assert refused.returncode != 0 and "seed" in refused.stderr
    assert {p.name: p.read_bytes() for p in (run_dir / ".hydra").iterdir()} == record


def test_pruning_keeps_the_checkpoint_eval_json_names(demos, tmp_path):
    """Evaluated at step 4, saved at 4 and at the end (5) with keep=1: the step-4 file stays."""
    run_dir = tmp_path / "run"
    prune = ["optim.total_steps=5", "eval.interval_steps=4", "checkpoint.keep=1"]
    run_recipe(demos, run_dir, *prune, "checkpoint.interval=4", "model.method=proprio_bc")
    named = Path(json.loads((run_dir / "eval.json").read_text())["checkpoint"])
    assert named.name == "checkpoint_000000004.pt" and named.is_file()
    assert (run_dir / "checkpoints" / "checkpoint_000000005.pt").is_file()


def test_eval_only_writes_eval_json(demos, map_bc_run, tmp_path):
    ckpts = map_bc_run / "checkpoints"
    # only eval.* (and logger.*, seed) on the command line: the checkpoint's config is the rest
    overrides = [
        f"eval.checkpoint={ckpts}",
        "eval.random_baseline=true",
        "eval.video=true",
        "logger.progress_bar=false",
    ]
    run_script("bc", tmp_path, overrides, env={"OMP_NUM_THREADS": "1"})
    videos = sorted(p.name for p in (tmp_path / "videos").glob("*.mp4"))
    assert videos == ["id_000000004_0.mp4", "ood_000000004_0.mp4"]  # the policy's, not random's
    episode = json.loads((tmp_path / "videos" / "ood_000000004_0.json").read_text())
    assert episode["seed"] == 1 and set(episode) == {"seed", "scene_id", "task_id"}
    assert 0 <= episode["scene_id"] < 20 and episode["task_id"] in (0, 1)  # an OOD scene
    out = json.loads((tmp_path / "eval.json").read_text())
    assert out["method"] == "Map-BC" and out["task"] == "SequentialPickPlace-v1"
    assert out["train_steps"] == 4
    assert out["checkpoint"] == str((ckpts / "checkpoint_000000004.pt").resolve())
    for name in ("id", "ood", "id/random", "ood/random"):
        assert out[f"eval/{name}/episodes"] == 1
        assert 0.0 <= out[f"eval/{name}/success_once"] <= 1.0
        assert 0.0 <= out[f"eval/{name}/success_at_end"] <= out[f"eval/{name}/success_once"]
        assert isinstance(out[f"eval/{name}/reward"], float)
    assert not (tmp_path / "checkpoints").exists()


@pytest.mark.parametrize("method", ["map_bc", "image_bc", "point_cloud", "uplifted"])
def test_methods_share_the_act_transformer_and_train(demos, method):
    utils = load_utils()
    cfg = tiny_cfg(demos, f"model.method={method}")
    utils.check_config(cfg)
    samples, meta, dims, camera = load_demos(cfg)
    assert camera == "hand_camera"
    assert samples.shape[0] == 2 * STEPS and len(meta) == 2
    assert samples["sensor_data", "hand_camera", "rgb"].dtype == torch.uint8
    assert samples["action_chunk"].shape == (2 * STEPS, 4, 8)
    parts, policy = make_bc_policy(cfg, dims, "hand_camera", torch.device("cpu"))
    load_map_bank(parts, cfg, "train")
    act = parts["act"]
    assert len(act.encoder.layers) == 1 and act.chunk_size == 4
    tokens = {
        "map_bc": ["image_features", "proprio", "task_embedding", "map_token"],
        "image_bc": ["image_features", "proprio", "task_embedding"],
        "point_cloud": ["image_features", "proprio", "task_embedding", ("pointcloud", "embedding")],
        "uplifted": [("uplift", "tokens"), "proprio", "task_embedding"],
    }[method]
    assert act.token_keys == tokens
    assert (type(act.encoder).__name__ == "RoPETransformerEncoder") == (method == "uplifted")
    from sbp_rl.objectives import ACTLoss
    from sbp_rl.train.models import trainable

    loss = ACTLoss(policy, decay=cfg.loss.decay)(samples[:6])["loss_act"]
    loss.backward()
    grads = [p.grad for p in trainable(parts)]
    assert all(g is not None for g in grads) and loss.item() > 0


SEMANTIC_HEADS = [
    "model.map_token.centroids=2",
    "model.map_token.learn_queries=false",
    "model.map_token.centroid_lattice={spacing:0.1,heights:[0.05]}",
    "model.map_token.centroid_origin=extra/tcp_pose",
    "model.map_token.centroid_first=extra/task_id",
    "model.map_token.normalize=true",
]
"""The BC study's map token (docs/results/bc): semantic heads seen from the gripper."""


@pytest.mark.parametrize("token", [[], SEMANTIC_HEADS], ids=["paper", "semantic_heads"])
def test_cached_map_features_give_the_actions_of_decoding_every_step(demos, token):
    """The CPU preset's bank decodes each map once at load; a sample carrying its own map is
    decoded by the frozen decoder at every call: the same action chunks."""
    from sbp_rl import keys
    from sbp_rl.train.models import init_map_queries

    cfg = tiny_cfg(demos, "preset=cpu", "model.map_token.dim=14", *token)
    samples, _, dims, camera = load_demos(cfg)
    parts, policy = make_bc_policy(cfg, dims, camera, torch.device("cpu"))
    load_map_bank(parts, cfg, "train")
    init_map_queries(cfg, parts)
    policy.eval()
    batch = samples[:6]
    with torch.no_grad():
        cached = policy(batch.clone())["action_chunk"]
        latent, coords, mask = parts["map_token"].lookup(batch["extra", "scene_id"])
        own = batch.clone()
        own[keys.MAP_LATENT], own[keys.MAP_COORDS], own[keys.MAP_MASK] = latent, coords, mask
        decoded = policy(own)["action_chunk"]
    assert cached.shape == (6, cfg.model.act.chunk_size, dims["action"])
    torch.testing.assert_close(cached, decoded, rtol=1e-5, atol=1e-6)
    if token:  # the requested object's offset from the gripper leads the token's centroids
        assert parts["map_token"].centroid_origin == ("extra", "tcp_pose")


def test_map_bank_looks_up_each_scene_and_encodes_each_once(demos):
    from tensordict import TensorDict

    from sbp_rl.mapping.map_file import load_map

    cfg = tiny_cfg(demos)
    parts, _ = make_bc_policy(cfg, {"action": 8, "proprio": 18}, "hand_camera", "cpu")
    bank = parts["map_token"]
    grid = HashGridMap.from_config(grid_config(cfg.mapping), num_maps=1)
    scenes = torch.tensor([1, 0, 1])
    for split in ("train", "ood"):
        load_map_bank(parts, cfg, split)
        latent, coords, mask = bank.lookup(scenes)
        for row, scene in enumerate(scenes.tolist()):
            grid.reset_maps([0], load_map(demos.maps / split / f"scene_{scene:03d}.pt"))
            features, valid = grid.vertex_features(-1, [0])
            n = int(valid.sum())
            assert int(mask[row].sum()) == n and not mask[row, n:].any()
            torch.testing.assert_close(latent[row, :n], features[0, valid[0]])
            torch.testing.assert_close(coords[row, :n], grid.vertex_coords()[valid[0]])
        tokens = bank(TensorDict({"extra": {"scene_id": scenes}}, [3]))["map_token"]
        torch.testing.assert_close(tokens, bank.encoder(latent, coords, mask))  # per sample
        torch.testing.assert_close(tokens[0], tokens[2])
        assert not torch.allclose(tokens[0], tokens[1])
        bank.eval()  # rollouts: each scene's token is computed once, until the weights may change
        with torch.no_grad():
            for _ in range(2):
                cached = bank(TensorDict({"extra": {"scene_id": scenes}}, [3]))["map_token"]
                torch.testing.assert_close(cached, tokens)
        assert sorted(i for _, i in bank._tokens) == [0, 1]
        bank.train()
        assert not bank._tokens
    with pytest.raises(KeyError, match=r"no map for scene ids \[500\]"):
        bank.lookup(torch.tensor([0, 500]))


def test_a_run_saved_before_the_newer_keys_resumes(demos):
    """A checkpoint's config without the keys added since (pool size, semantic heads) is
    compared as if it held the values that run had in effect; a real change is still refused."""
    from sbp_rl.runs import check_resume

    utils = load_utils()
    cfg = tiny_cfg(demos)
    old = OmegaConf.to_container(cfg, resolve=True)
    del old["model"]["image"]["pool_size"]
    for key in [k.rsplit(".", 1)[1] for k in utils.ADDED_KEYS if "map_token" in k]:
        del old["model"]["map_token"][key]
    check_resume(cfg, {"config": old}, "ckpt.pt", utils.RESUME_GROUPS, added=utils.ADDED_KEYS)
    with pytest.raises(ConfigError, match="model.image.pool_size"):
        check_resume(cfg, {"config": old}, "ckpt.pt", utils.RESUME_GROUPS)
    changed = tiny_cfg(demos, "model.image.pool_size=4")
    with pytest.raises(ConfigError, match="model.image.pool_size"):
        check_resume(
            changed, {"config": old}, "ckpt.pt", utils.RESUME_GROUPS, added=utils.ADDED_KEYS
        )


def test_config_errors_name_the_problem(demos, tmp_path):
    utils = load_utils()

    def fails(match, *overrides):
        with pytest.raises(utils.ConfigError, match=match):
            utils.check_config(tiny_cfg(demos, *overrides))

    with initialize_config_dir(str(RECIPE_DIR), version_base="1.3"):
        with pytest.raises(ConfigCompositionException, match="model.act.layers"):
            compose("config", overrides=["model.act.layers=2"])
    fails("model.method must be one of", "model.method=rnn")
    fails(r"optim.lr must be a number >= 0.0, got -0.1", "optim.lr=-0.1")  # types: test_schemas
    fails(r"data.batch_size must be an integer >= 1, got 0", "data.batch_size=0")
    fails(r"model.act.dropout must be a number in \[0.0, 1.0\], got 1.5", "model.act.dropout=1.5")
    fails(r"eval.video_episodes must be an integer >= 1", "eval.video_episodes=0")
    fails(r"eval.seeds must hold integers in \[0, 4294967295\], got \[-5\]", "eval.seeds=[-5]")
    fails(r"model.image.pool_size must be an integer >= 1", "model.image.pool_size=0")
    fails(
        r"centroid_origin='extra/tcp_pose' moves the semantic heads' centroids, and "
        r"model.map_token.centroids=0 gives none",
        "model.map_token.centroid_origin=extra/tcp_pose",
    )
    fails(r"missing map file .*scene_107\.pt", "mapping.scene_ids=[0,1,107]")
    leaves = r"leaves scenes \[2, 3, 4, 5, 6, '...'\] of split 'train'"
    fails(leaves, "mapping.scene_ids=[0,1]", "eval.at_end=true")
    fails("episode 1 is of scene 1", "mapping.scene_ids=[0]")
    fails("decoder_fingerprint", "mapping.decoder.seed=3")  # maps fitted with another decoder
    fails("mapping.decoder.path: no decoder file", "mapping.decoder.path=/nonexistent/decoder.pt")
    fails("data.path: no demonstration file", f"data.path={tmp_path / 'none.h5'}")
    fails(
        r"lacks observation entries \['extra/nothing'\]",
        "model.state_keys=[agent/qpos,extra/nothing]",
    )
    fails("control_mode", "env.control_mode=pd_joint_delta_pos")
    fails("camera_size=64", "env.camera_size=64")
    fails("back-projects depth", "model.method=point_cloud", "env.obs_mode=rgb")
    fails("multiple of 6", "model.method=uplifted", "model.act.d_model=16")
    fails("mapping.map_dir", "mapping.map_dir=null")
    meta = json.loads(demos.h5.with_suffix(".json").read_text())
    meta["episodes"][1]["map_file"] = "train/other.pt"
    (tmp_path / "demos.json").write_text(json.dumps(meta))
    shutil.copy(demos.h5, tmp_path / "demos.h5")
    fails("names map file 'train/other.pt'", f"data.path={tmp_path / 'demos.h5'}")
    for edit, match in (
        (lambda m: m["episodes"][1].pop("scene_id"), "episode 1 has no scene_id"),
        (lambda m: m.pop("env_info"), "has no env_info.env_id"),
        (lambda m: m["episodes"][0].pop("control_mode"), r"episodes \[0\] name no control_mode"),
    ):
        meta = json.loads(demos.h5.with_suffix(".json").read_text())
        edit(meta)
        (tmp_path / "demos.json").write_text(json.dumps(meta))
        fails(match, f"data.path={tmp_path / 'demos.h5'}")


def test_ddp_two_ranks_stay_in_sync(demos, tmp_path):
    proc = run_recipe(demos, tmp_path, "model.method=image_bc", torchrun=True)
    state = load_checkpoint(latest_checkpoint(tmp_path / "checkpoints"))
    assert state["world_size"] == 2 and state["final"] and state["step"] == 4
    digests = state["param_digests"]
    assert len(digests) == 2 and digests[0] == digests[1], proc.stderr[-2000:]
    # the ranks drew different minibatches (seeds derived from (seed, rank, step), see
    # tests/test_runs.py), so equal parameters mean the gradients were averaged


def test_eval_only_config_takes_eval_logger_and_seed_from_the_command_line(demos, tmp_path):
    from sbp_rl.runs import eval_only_config

    saved = tiny_cfg(demos, "model.method=uplifted", "eval.seeds=[1]")
    now = tiny_cfg(demos, "eval.seeds=[7,8]", "seed=3", "logger.backend=")
    overrides = ["eval.seeds=[7,8]", "seed=3", "logger.backend="]
    ckpt = tmp_path / "checkpoint.pt"
    cfg = eval_only_config(now, OmegaConf.to_container(saved), overrides, ckpt)
    assert list(cfg.eval.seeds) == [7, 8] and cfg.seed == 3 and not cfg.logger.backend
    assert cfg.model.method == "uplifted" and cfg.eval.checkpoint == str(ckpt)
    # the model is the checkpoint's: an override of it is refused, not silently dropped
    with pytest.raises(ConfigError, match=r"model\.act\.d_model=48"):
        eval_only_config(
            now, OmegaConf.to_container(saved), [*overrides, "model.act.d_model=48"], ckpt
        )


def test_presets_compose_over_the_paper_sizes():
    """The default is the paper's ACT depth; preset=cpu replaces the sizes it names, nothing else."""
    paper = compose_config("bc", [])
    cpu = compose_config("bc", ["preset=cpu"])
    assert (paper.model.act.num_encoder_layers, paper.model.act.num_decoder_layers) == (4, 6)
    assert paper.model.act.chunk_size == cpu.model.act.chunk_size == 16
    assert (cpu.model.act.num_encoder_layers, cpu.model.act.num_decoder_layers) == (1, 1)
    assert cpu.model.map_token.aggregator == "pointnet" and cpu.model.act.d_model == 96
    assert cpu.eval == paper.eval and cpu.optim == paper.optim and cpu.loss == paper.loss
    assert "preset" not in cpu  # a config group of overrides, not a key of the run's config


def test_the_pretrained_image_encoder_reads_features_made_once_per_frame(demos):
    """``model.image.type=efficientnet_lite0``: the demonstration frames carry the frozen
    backbone's features (what it gives those images, recomputed here), the policy trains only its
    MLP over them, and the eval env writes the same features every step."""
    from sbp_rl.modules.encoders.efficientnet import EfficientNetImageFeatures
    from sbp_rl.objectives import ACTLoss
    from sbp_rl.train.models import trainable

    cfg = tiny_cfg(demos, "model.method=image_bc", "model.image.type=efficientnet_lite0")
    load_utils().check_config(cfg)
    samples, _, dims, camera = load_demos(cfg)
    rgb = samples["sensor_data", camera, "rgb"]
    expected = EfficientNetImageFeatures(2)(rgb)
    torch.testing.assert_close(samples["image_backbone"], expected, atol=1e-4, rtol=1e-4)
    assert dims["image_backbone"] == 1280
    parts, policy = make_bc_policy(cfg, dims, camera, torch.device("cpu"))
    assert parts["image"].in_keys == ["image_backbone"]
    loss = ACTLoss(policy, decay=cfg.loss.decay)(samples[:6])["loss_act"]
    loss.backward()
    assert all(p.grad is not None for p in trainable(parts))
    env = load_utils().make_eval_env(cfg, "train", camera)
    try:
        assert env.observation_spec["image_backbone"].shape[-1] == 1280
        td = env.reset()
        features = EfficientNetImageFeatures(2)(td["sensor_data", camera, "rgb"])
        torch.testing.assert_close(td["image_backbone"], features, atol=1e-4, rtol=1e-4)
    finally:
        env.close()


def test_uplifted_lifts_the_pretrained_backbones_patches(demos):
    """Uplifted with ``model.image.type=efficientnet_lite0``: its tokens are the frozen backbone's
    patch features (computed once per frame; recomputed here), placed at their patches' depth."""
    from sbp_rl.modules.encoders.efficientnet import EfficientNetPatchEncoder
    from sbp_rl.objectives import ACTLoss

    cfg = tiny_cfg(demos, "model.method=uplifted", "model.image.type=efficientnet_lite0")
    samples, _, dims, camera = load_demos(cfg)
    expected = EfficientNetPatchEncoder((16, 32))(samples["sensor_data", camera, "rgb"])
    assert expected.shape[1:] == (2, 2, 432)  # a 32-pixel camera: 2 x 2 patches
    torch.testing.assert_close(samples["uplift", "patches"], expected, atol=1e-4, rtol=1e-4)
    parts, policy = make_bc_policy(cfg, dims, camera, torch.device("cpu"))
    assert parts["uplift"].in_keys[0] == ("uplift", "patches")
    td = policy(samples[:6].clone())
    assert td["uplift", "tokens"].shape == (6, 4, cfg.model.uplift.dim)
    ACTLoss(policy, decay=cfg.loss.decay)(samples[:6])["loss_act"].backward()
    env = load_utils().make_eval_env(cfg, "train", camera)
    try:
        assert env.observation_spec["uplift", "patches"].shape[-3:] == (2, 2, 432)
    finally:
        env.close()
