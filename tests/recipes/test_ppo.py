"""The PPO recipe end to end through Hydra: both curriculum stages, maps, exact resume, config errors.

Runs ``python recipes/ppo/ppo.py key=value ...`` in subprocesses with tiny overrides (TorchRL's
recipe smoke-test pattern), on SequentialPickPlace-v1 with 20-step episodes.
"""

from __future__ import annotations

import importlib.util
import json
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest
import torch

from sbp_rl.checkpoint import latest_checkpoint, load_checkpoint
from sbp_rl.mapping.config import encoder_identity
from sbp_rl.mapping.decoder_file import save_decoder
from sbp_rl.modules.latent_map.decoder import LatentDecoder
from sbp_rl.runs import eval_only_config
from sbp_rl.train.ppo_env import env_factory
from sbp_rl.train.ppo_models import load_stage1, make_ppo_models
from tests.recipes import recipe_helpers
from tests.recipes.recipe_helpers import TINY_MAPPING, compose_config, run_script, write_scene_maps

pytestmark = pytest.mark.maniskill

TINY = [
    "env.env_id=SequentialPickPlace-v1",
    "env.obs_mode=state_dict",
    "env.split=train",
    "env.max_episode_steps=20",
    "collector.total_frames=80",
    "collector.frames_per_batch=40",
    "loss.mini_batch_size=20",
    "loss.ppo_epochs=2",
    "model.hidden_dim=32",
    "model.num_layers=1",
    "model.map_token.dim=8",
    "model.map_token.pointnet.hidden_dims=[16]",
    "model.map_token.pointnet.out_dim=16",
    "model.map_token.num_heads=2",
    "model.task_embedding.dim=4",
    *TINY_MAPPING,
    "mapping.steps_per_update=2",
    "mapping.update_every=5",
    "mapping.encoder.patch_size=16",
    "eval.at_end=false",
    "logger.progress_bar=false",
]
"""Overrides that make a run take seconds: 2 iterations of 40 frames."""


EVAL = ["eval.at_end=true", "eval.seeds=[7]", "eval.episodes_per_seed=1"]
"""A small evaluation: one episode per split."""


def run_recipe(
    run_dir: Path, *overrides: str, check: bool = True, tiny: bool = True, env: dict | None = None
) -> subprocess.CompletedProcess:
    overrides = (*(TINY if tiny else []), *overrides)
    return run_script("ppo", run_dir, overrides, env=env, check=check)


def load_utils():
    return recipe_helpers.load_utils("ppo")


def tiny_cfg(*overrides: str):
    return compose_config("ppo", [*TINY, *overrides])


def write_maps(cfg, root: Path, decoder=None) -> None:
    """One small prior map file per train and OOD scene, fitted to ``decoder`` (default: the config's)."""

    def fill(grid, split, scene):
        grid.mark_observed(torch.tensor([[0.0, 0.0, 0.05], [0.1, 0.2, 0.1]]))

    write_scene_maps(cfg, root, fill, decoder)


def final_state(run_dir: Path) -> dict:
    return load_checkpoint(latest_checkpoint(run_dir / "checkpoints"))


def csv_rows(run_dir: Path, metric: str) -> list[str]:
    return recipe_helpers.csv_rows(run_dir, "ppo_logging", metric)


@pytest.fixture(scope="module")
def stage1(tmp_path_factory) -> Path:
    """A stage-1 run (no map, zero token) of 2 iterations, evaluated at the end: the reference of
    the resume test and the checkpoint of the evaluation-only tests."""
    run_dir = tmp_path_factory.mktemp("stage1")
    run_recipe(run_dir, *EVAL)
    return run_dir


def test_stage1_run_writes_config_logs_and_checkpoints(stage1):
    state = final_state(stage1)
    assert state["stage"] == 1 and state["iteration"] == 2 and state["collected_frames"] == 80
    assert state["final"] is True
    assert not any(k.startswith("map_token.") for k in state["model"])
    assert (stage1 / ".hydra" / "config.yaml").is_file()
    assert [p.name for p in (stage1 / "checkpoints").iterdir()] != []
    rows = csv_rows(stage1, "train/loss_objective")
    assert [r.split(",")[0] for r in rows] == ["40", "80"]
    assert len(csv_rows(stage1, "time/fps")) == 2


def test_training_writes_eval_json(stage1):
    result = json.loads((stage1 / "eval.json").read_text())
    assert result["method"] == "No map" and result["task"] == "SequentialPickPlace-v1"
    assert result["collected_frames"] == 80
    assert result["checkpoint"] == str(latest_checkpoint(stage1 / "checkpoints").resolve())
    from sbp_rl.train.eval_files import ADDED_METRICS, METRICS

    metrics = {f"eval/{s}/{m}" for s in ("id", "ood") for m in (*METRICS, *ADDED_METRICS)}
    assert set(result) == {"method", "task", "collected_frames", "checkpoint", "episodes", *metrics}
    assert result["eval/id/episodes"] == result["eval/ood/episodes"] == 1
    # each episode's outcomes (what the studies' intervals resample), the paper's ER in [0, 1]
    assert set(result["episodes"]) == {"id", "ood"}
    for split, outcomes in result["episodes"].items():
        assert len(outcomes["success_at_end"]) == 1
        assert outcomes["reward_per_step"] == [
            pytest.approx(result[f"eval/{split}/reward_per_step"])
        ]
        assert 0.0 <= result[f"eval/{split}/reward_per_step"] <= 1.0


def test_eval_only_rebuilds_the_run_from_the_checkpoint(stage1, tmp_path):
    """Evaluation only, without the training overrides: the checkpoint's config rebuilds the env
    and the model (the defaults would build PickCube-v1 and a 256-wide policy, which the weights
    do not fit), the numbers repeat from run to run and match the training run's evaluation;
    recording videos (the first run) changes none of them."""
    import imageio.v3 as iio
    from omegaconf import OmegaConf

    first, second = tmp_path / "first", tmp_path / "second"
    run_recipe(first, f"eval.checkpoint={stage1 / 'checkpoints'}", "eval.video=true", tiny=False)
    ckpt = latest_checkpoint(stage1 / "checkpoints")
    run_recipe(second, f"eval.checkpoint={ckpt}", "logger.backend=", "seed=5", tiny=False)
    a, b = (json.loads((d / "eval.json").read_text()) for d in (first, second))
    reference = json.loads((stage1 / "eval.json").read_text())
    assert a == b  # evaluation-only runs repeat exactly, videos recorded or not
    # ... and match the training run's evaluation: its outcomes exactly, the dense reward to its
    # fifth digit (its eval env also stepped the state-statistics fit: CPU PhysX then differs
    # in the last digits where objects are touched)
    for split, outcomes in reference["episodes"].items():
        assert outcomes["success_at_end"] == b["episodes"][split]["success_at_end"]
        assert outcomes["reward_per_step"] == pytest.approx(
            b["episodes"][split]["reward_per_step"], rel=1e-3
        )
    for key, value in reference.items():
        if isinstance(value, float):
            assert b[key] == pytest.approx(value, rel=1e-3), key
        elif key != "episodes":
            assert b[key] == value, key
    assert a["checkpoint"] == str(ckpt.resolve())
    used = OmegaConf.to_container(OmegaConf.load(first / ".hydra" / "config.yaml"))
    saved = load_checkpoint(ckpt)["config"]
    assert used.pop("eval")["checkpoint"] == str(ckpt.resolve())
    saved.pop("eval")
    assert used == saved
    used = OmegaConf.load(second / ".hydra" / "config.yaml")
    assert used.seed == 5 and not used.logger.backend  # eval/logger/seed overrides apply
    assert (first / "ppo_logging").is_dir() and not (second / "ppo_logging").exists()
    assert not (first / "checkpoints").exists()  # nothing trained
    videos = sorted(p.name for p in (first / "videos").glob("*.mp4"))
    frames = reference["collected_frames"]
    assert videos == [f"id_{frames:09d}_0.mp4", f"ood_{frames:09d}_0.mp4"]
    episode = json.loads((first / "videos" / f"ood_{frames:09d}_0.json").read_text())
    assert set(episode) == {"seed", "scene_id", "task_id"}  # the recorded episode, named
    clip = iio.imread(first / "videos" / videos[0])  # [T, H, W, 3]: reset + 20 steps, 2 cameras
    assert clip.shape[0] == 21 and clip.shape[2] == 2 * clip.shape[1]
    (listed,) = (first / "ppo_logging").glob("*/videos.txt")
    assert "eval/ood/video_0" in listed.read_text()
    assert not (second / "videos").exists()


def test_eval_only_config_and_errors(stage1, tmp_path):
    utils = load_utils()
    ckpt = latest_checkpoint(stage1 / "checkpoints")
    saved = load_checkpoint(ckpt)["config"]
    cfg = tiny_cfg(f"eval.checkpoint={ckpt}", "eval.episodes_per_seed=3")
    out = eval_only_config(
        cfg, saved, [f"eval.checkpoint={ckpt}", "eval.episodes_per_seed=3"], ckpt
    )
    assert out.eval.episodes_per_seed == 3 and out.eval.seeds == [7]
    with pytest.raises(utils.ConfigError, match=r"env\.env_id=PickCube-v1"):
        eval_only_config(cfg, saved, ["env.env_id=PickCube-v1", "seed=1"], ckpt)
    # a stage-2 checkpoint evaluates without its stage-1 checkpoint (the weights are all in it)
    stage2 = ["curriculum.stage=2", "mapping.mode=online", f"eval.checkpoint={ckpt}"]
    utils.check_config(tiny_cfg(*stage2, f"curriculum.init_from={tmp_path / 'gone.pt'}"))
    assert utils.method_name(tiny_cfg(*stage2)) == "Map-RL (online)"
    (tmp_path / "empty").mkdir()
    with pytest.raises(utils.ConfigError, match="eval.checkpoint: no checkpoint file"):
        utils.load_eval_checkpoint(tmp_path / "empty")
    (tmp_path / "junk.pt").write_bytes(b"junk")
    with pytest.raises(utils.ConfigError, match="eval.checkpoint: cannot read"):
        utils.load_eval_checkpoint(tmp_path / "junk.pt")


def test_resume_continues_identically(stage1, tmp_path):
    run_recipe(tmp_path, "collector.total_frames=40")
    assert final_state(tmp_path)["iteration"] == 1
    # rows logged after the checkpoint by a run that then died: the resumed run logs them again
    (exp,) = (tmp_path / "ppo_logging").iterdir()
    with (exp / "scalars" / "train" / "reward.csv").open("a") as f:
        f.write("80,123.0\n")
    run_recipe(tmp_path, "checkpoint.resume=true")
    resumed, reference = final_state(tmp_path), final_state(stage1)
    assert resumed["iteration"] == 2 and resumed["collected_frames"] == 80
    for key, value in reference["model"].items():
        torch.testing.assert_close(resumed["model"][key], value, rtol=0, atol=0, msg=key)
    assert csv_rows(tmp_path, "train/loss_objective") == csv_rows(stage1, "train/loss_objective")
    assert csv_rows(tmp_path, "train/reward") == csv_rows(stage1, "train/reward")
    # a fresh run in that run dir is refused: it would prune or later resume the other run's files
    kept = sorted(p.name for p in (tmp_path / "checkpoints").iterdir())
    record = {p.name: p.read_bytes() for p in (tmp_path / ".hydra").iterdir()}
    fresh = run_recipe(tmp_path, "seed=7", check=False)
    assert fresh.returncode != 0 and "checkpoint.resume=true to continue it" in fresh.stderr
    assert sorted(p.name for p in (tmp_path / "checkpoints").iterdir()) == kept
    # ... and leaves the run's record alone (Hydra wrote the refused config there before)
    assert {p.name: p.read_bytes() for p in (tmp_path / ".hydra").iterdir()} == record
    assert set(record) == {"config.yaml", "hydra.yaml", "overrides.yaml"}


def test_an_evaluation_between_batches_leaves_training_unchanged(stage1, tmp_path):
    """Evaluating draws from the RNG and steps its own envs (under ``fork_rng``): the weights
    after the next batch are those of a run that did not evaluate then (the stage-1 fixture)."""
    run_recipe(tmp_path, *EVAL, "eval.interval_frames=40")
    assert [r.split(",")[0] for r in csv_rows(tmp_path, "eval/id/reward")] == ["40", "80"]
    evaluated, reference = final_state(tmp_path), final_state(stage1)
    for key, value in reference["model"].items():
        torch.testing.assert_close(evaluated["model"][key], value, rtol=0, atol=0, msg=key)


def test_stage2_online_map_with_priors_multi_collector(stage1, tmp_path):
    maps = tmp_path / "maps"
    write_maps(tiny_cfg(), maps)
    run_dir = tmp_path / "run"
    overrides = [
        "curriculum.stage=2",
        f"curriculum.init_from={stage1 / 'checkpoints'}",
        "mapping.mode=online",
        f"mapping.map_dir={maps}",
        "collector.backend=multi",
        "collector.total_frames=40",
        "eval.at_end=true",
        "eval.seeds=[7]",
        "eval.episodes_per_seed=1",
        "eval.random_baseline=true",
    ]
    run_recipe(run_dir, *overrides)
    state = final_state(run_dir)
    assert state["stage"] == 2
    stage1_model = final_state(stage1)["model"]
    assert any(k.startswith("map_token.") for k in state["model"])
    assert set(stage1_model) < set(state["model"])
    gate = float(csv_rows(run_dir, "train/map_gate")[0].split(",")[1])
    assert 0.0 < gate < 0.1  # the gate starts nearly closed
    observed = float(csv_rows(run_dir, "train/map_observed")[0].split(",")[1])
    assert observed > 0.0  # the priors mark vertices as observed
    updated = float(csv_rows(run_dir, "train/map_updated")[0].split(",")[1])
    assert 0.0 < updated <= 0.5  # online refits change the map on some steps, not on all
    result = json.loads((run_dir / "eval.json").read_text())
    assert result["method"] == "Map-RL (online)"
    assert result["checkpoint"] == str(latest_checkpoint(run_dir / "checkpoints").resolve())
    for split in ("id", "ood"):
        for name in ("success_once", "success_at_end", "reward"):
            assert f"eval/{split}/{name}" in result
            assert f"eval/{split}/random/{name}" in result
        assert result[f"eval/{split}/episodes"] == 1


def processes_using(path: Path) -> list[str]:
    """Command lines of the running processes that mention ``path``."""
    found = []
    for proc in Path("/proc").iterdir():
        try:
            cmdline = (proc / "cmdline").read_bytes().replace(b"\0", b" ").decode()
        except OSError:
            continue
        if str(path) in cmdline:
            found.append(cmdline)
    return found


@pytest.mark.skipif(importlib.util.find_spec("ray") is None, reason="needs ray")
def test_ray_backend_two_workers(tmp_path):
    """Two Ray workers on a local cluster: frames per iteration, weights reaching the workers
    (the collected actions' log-probs are the current policy's), a clean end, and, stopped after
    one iteration and resumed, bitwise the uninterrupted run of the multi-process backend
    (docs/ppo.md, docs/scaling.md)."""
    ray_tmp = Path(tempfile.mkdtemp(prefix="ray", dir="/tmp"))  # short: Ray's socket paths
    small = {
        "RAY_TMPDIR": str(ray_tmp),
        "RAY_USAGE_STATS_ENABLED": "0",
        "RAY_memory_monitor_refresh_ms": "0",
    }
    overrides = [
        "collector.backend=ray",
        "collector.num_workers=2",
        "collector.ray.object_store_memory=100000000",
        "optim.lr=0.01",  # large steps: stale weights on the workers would show at once
    ]
    ray_dir, multi_dir = tmp_path / "ray", tmp_path / "multi"
    try:
        run_recipe(ray_dir, *overrides, "collector.total_frames=40", env=small)
        assert final_state(ray_dir)["iteration"] == 1
        proc = run_recipe(ray_dir, *overrides, "checkpoint.resume=true", env=small)
        for _ in range(50):  # the cluster's processes may take a moment to exit
            if not processes_using(ray_tmp):
                break
            time.sleep(0.2)
        leftover = processes_using(ray_tmp)
        started = any(ray_tmp.iterdir())
    finally:
        shutil.rmtree(ray_tmp, ignore_errors=True)
    assert leftover == [] and started  # the local cluster was there, and is gone
    state = final_state(ray_dir)
    assert state["iteration"] == 2 and state["collected_frames"] == 80 and state["final"]
    assert [r.split(",")[0] for r in csv_rows(ray_dir, "train/loss_objective")] == ["40", "80"]
    ratios = [float(r.split(",")[1]) for r in csv_rows(ray_dir, "train/behaviour_log_ratio")]
    assert len(ratios) == 2 and max(ratios) < 1e-4, ratios
    assert "Traceback" not in proc.stderr
    run_recipe(multi_dir, *overrides[1:2], "collector.backend=multi", overrides[-1])
    multi = final_state(multi_dir)
    for key, value in multi["model"].items():
        torch.testing.assert_close(state["model"][key], value, rtol=0, atol=0, msg=key)
    for name in ("train/loss_objective", "train/reward"):
        assert csv_rows(ray_dir, name) == csv_rows(multi_dir, name), name


def test_stage2_offline_reads_scene_tokens_from_its_bank_and_evaluates_online(stage1, tmp_path):
    """Offline maps stay out of the env and the batch (the policy's bank encodes each scene once);
    the same stage-2 checkpoint evaluates with online mapping and displaced objects, and only
    evaluation conditions may change in an evaluation-only run."""
    maps = tmp_path / "maps"
    write_maps(tiny_cfg(), maps)
    run_dir = tmp_path / "offline"
    overrides = [
        "curriculum.stage=2",
        f"curriculum.init_from={stage1 / 'checkpoints'}",
        "mapping.mode=offline",
        f"mapping.map_dir={maps}",
        "model.map_token.gate_bias=0",
        "model.map_token.normalize=true",
        "model.map_token.centroids=2",
        "model.map_token.queries=[red cube]",
        "model.map_token.centroid_origin=extra/tcp_pose",  # offsets from the gripper
        "model.map_token.centroid_first=extra/task_id",  # the requested object first
        "collector.backend=multi",
        "collector.total_frames=40",
        *EVAL,
    ]
    run_recipe(run_dir, *overrides)
    result = json.loads((run_dir / "eval.json").read_text())
    assert result["method"] == "Map-RL (offline)"
    gate = float(csv_rows(run_dir, "train/map_gate")[0].split(",")[1])
    assert abs(gate - 0.5) < 0.05  # this run's gate_bias, not the stage-1 checkpoint's
    assert float(csv_rows(run_dir, "train/map_token_effect")[0].split(",")[1]) > 0.0
    assert not list(run_dir.glob("ppo_logging/*/scalars/train/map_observed.csv"))  # no latents
    online = tmp_path / "online"
    run_recipe(
        online,
        f"eval.checkpoint={run_dir / 'checkpoints'}",
        "mapping.mode=online",
        "+env.kwargs.robot_init_qpos_noise=0.0",
        *EVAL[1:],
        tiny=False,
    )
    assert json.loads((online / "eval.json").read_text())["method"] == "Map-RL (online)"
    follower = tmp_path / "follower"  # the scripted reference over the same checkpoint's token
    run_recipe(
        follower,
        f"eval.checkpoint={run_dir / 'checkpoints'}",
        "eval.policy=token_follower",
        *EVAL[1:],
        tiny=False,
    )
    followed = json.loads((follower / "eval.json").read_text())
    assert followed["method"] == "Token follower (offline)"
    assert followed["episodes"] != result["episodes"]  # another controller, other episodes
    proc = run_recipe(
        tmp_path / "refused",
        f"eval.checkpoint={run_dir / 'checkpoints'}",
        "model.hidden_dim=8",
        tiny=False,
        check=False,
    )
    assert proc.returncode != 0 and "model.hidden_dim=8" in proc.stderr


def test_stage2_resume_continues_identically(stage1, tmp_path):
    """A stage-2 run (offline maps, the semantic heads, multi-process collection) stopped after
    one batch and resumed ends with the weights and logs of the run that was not stopped."""
    maps = tmp_path / "maps"
    write_maps(tiny_cfg(), maps)
    common = [
        "curriculum.stage=2",
        f"curriculum.init_from={stage1 / 'checkpoints'}",
        "mapping.mode=offline",
        f"mapping.map_dir={maps}",
        "model.map_token.gate_bias=0",
        "model.map_token.centroids=2",
        "model.map_token.queries=[red cube]",
        "model.map_token.centroid_origin=extra/tcp_pose",
        "collector.backend=multi",
    ]
    whole, parts = tmp_path / "whole", tmp_path / "parts"
    run_recipe(whole, *common)
    run_recipe(parts, *common, "collector.total_frames=40")
    assert final_state(parts)["iteration"] == 1
    run_recipe(parts, *common, "checkpoint.resume=true")
    resumed, reference = final_state(parts), final_state(whole)
    assert resumed["iteration"] == reference["iteration"] == 2
    for key, value in reference["model"].items():
        torch.testing.assert_close(resumed["model"][key], value, rtol=0, atol=0, msg=key)
    for name in ("train/loss_objective", "train/reward", "train/map_gate"):
        assert csv_rows(parts, name) == csv_rows(whole, name), name


def test_bank_tokens_give_the_actions_of_the_maps_themselves(stage1, tmp_path):
    """The per-scene token cache of collection (no gradients) gives the same actions as encoding
    each sample's own map."""
    from torchrl.envs import ExplorationType, set_exploration_type

    maps = tmp_path / "maps"
    write_maps(tiny_cfg(), maps)
    offline = ["curriculum.stage=2", "mapping.mode=offline", f"mapping.map_dir={maps}"]
    cfg = tiny_cfg(*offline, "eval.at_end=true")
    env = env_factory(cfg, "train")()
    try:
        parts, actor, _ = make_ppo_models(cfg, env, torch.device("cpu"))
        load_stage1(parts, latest_checkpoint(stage1 / "checkpoints"))
        td = env.reset()
        bank = parts["map_token"]
        latent, coords, mask = bank.lookup(td["extra", "scene_id"].reshape(1))
        own = td.clone().set(("map", "latent"), latent[0]).set(("map", "coords"), coords[0])
        own.set(("map", "mask"), mask[0])
        with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
            cached = [actor(td.clone())["action"] for _ in range(2)]
            direct = actor(own)["action"]
        assert bank._tokens  # the scene's token was cached
        torch.testing.assert_close(cached[0], cached[1])
        torch.testing.assert_close(cached[1], direct)
    finally:
        env.close()


def test_stage1_weights_load_into_stage2(stage1, tmp_path):
    cfg = tiny_cfg("curriculum.stage=2", "mapping.mode=online")
    env = env_factory(cfg, "train")()
    try:
        parts, actor, critic = make_ppo_models(cfg, env, torch.device("cpu"))
        path = latest_checkpoint(stage1 / "checkpoints")
        load_stage1(parts, path)
        saved = load_checkpoint(path)["model"]
        for key, value in parts.state_dict().items():
            if key.startswith("map_token."):
                assert key not in saved
            else:
                torch.testing.assert_close(value, saved[key], rtol=0, atol=0, msg=key)
        td = actor(env.reset())
        assert td["action"].shape == env.action_spec.shape
        assert td["map_token"].shape == (8,)
    finally:
        env.close()


def test_unknown_key_fails_before_any_work(tmp_path):
    proc = run_recipe(tmp_path, "collector.frames_per_batc=10", check=False)
    assert proc.returncode != 0
    assert "frames_per_batc" in proc.stderr
    assert not (tmp_path / "checkpoints").exists()


def test_a_run_dir_in_use_is_refused(tmp_path):
    """A second run in a run dir whose owner lives (here: this test's process) stops at once."""
    import os

    from sbp_rl.run_lock import RunLock

    with RunLock(tmp_path):
        proc = run_recipe(tmp_path, check=False)
    assert proc.returncode != 0 and f"is in use by pid {os.getpid()}" in proc.stderr
    assert not (tmp_path / "checkpoints").exists() and not (tmp_path / ".hydra").exists()


def test_missing_map_file_fails_before_any_work(tmp_path):
    maps = tmp_path / "maps"
    write_maps(tiny_cfg(), maps)
    (maps / "ood" / "scene_013.pt").unlink()
    (tmp_path / "stage1.pt").write_bytes(b"")  # never read: the map check fails first
    run_dir = tmp_path / "run"
    proc = run_recipe(
        run_dir,
        "curriculum.stage=2",
        f"curriculum.init_from={tmp_path / 'stage1.pt'}",
        "mapping.mode=offline",
        f"mapping.map_dir={maps}",
        "eval.at_end=true",
        check=False,
    )
    assert proc.returncode != 0
    assert "scene_013.pt" in proc.stderr and "missing map file" in proc.stderr
    assert not (run_dir / "checkpoints").exists()


def test_config_errors_name_the_problem(tmp_path):
    utils = load_utils()
    maps = tmp_path / "maps"
    other = LatentDecoder(4, 384, hidden_dim=16, num_layers=2)
    write_maps(tiny_cfg(), maps, decoder=other)
    (tmp_path / "stage1.pt").write_bytes(b"")
    name, _ = encoder_identity(tiny_cfg().mapping)
    save_decoder(tmp_path / "decoder.pt", other, encoder_name=name)
    save_decoder(tmp_path / "foreign.pt", other, encoder_name="dinov2_vits14")
    offline = [
        "curriculum.stage=2",
        f"curriculum.init_from={tmp_path / 'stage1.pt'}",
        "mapping.mode=offline",
        f"mapping.map_dir={maps}",
    ]
    utils.check_config(tiny_cfg(*offline, f"mapping.decoder.path={tmp_path / 'decoder.pt'}"))
    cases = {
        "encoder_name": [*offline, f"mapping.decoder.path={tmp_path / 'foreign.pt'}"],
        "no decoder file": [*offline, f"mapping.decoder.path={tmp_path / 'nothing.pt'}"],
        "decoder_fingerprint": offline,
        "curriculum.init_from": ["curriculum.stage=2", "mapping.mode=online"],
        "mapping.mode=none": ["mapping.mode=online"],
        "model.use_image": ["model.use_image=true"],
        "loss.mini_batch_size": ["loss.mini_batch_size=30"],
        "collector.num_workers": ["collector.backend=multi", "collector.num_workers=3"],
        "mapping.mode must be": ["mapping.mode=sometimes"],
        "mapping.update_delay must be in [0, mapping.update_every=5]": ["mapping.update_delay=6"],
        "collector.backend must be": ["collector.backend=spark"],
        "eval.seeds must hold integers in [0, 4294967295], got [-5]": ["eval.seeds=[1,-5]"],
        "seed must be an integer in [0, 4294967295]": [f"seed={2**70}"],
        "eval.policy=token_follower follows the map token": ["eval.policy=token_follower"],
        "split evenly": ["collector.backend=ray", "collector.num_workers=3"],
        "collector.ray.num_cpus": ["collector.backend=ray", "collector.ray.num_cpus=0"],
        "loss.gamma must be a number in [0.0, 1.0], got 2.0": ["loss.gamma=2.0"],
        "collector.total_frames must be an integer >= 1, got 0": ["collector.total_frames=0"],
        "eval.max_steps must be an integer >= 1, got 0": ["eval.max_steps=0"],
        "env.camera_size must be an integer >= 1, got 0": ["env.camera_size=0"],
        "bounds_max (-5.0, 0.1, 0.1) must exceed bounds_min": [
            *offline[:2],
            "mapping.mode=online",
            "mapping.grid.bounds_max=[-5.0,0.1,0.1]",
        ],
        "resolutions must be positive": [
            *offline[:2],
            "mapping.mode=online",
            "mapping.grid.resolutions=[0.1,0]",
        ],
        "table_size must be a power of two": [
            *offline[:2],
            "mapping.mode=online",
            "mapping.grid.hashed=true",
            "mapping.grid.table_size=1000",
        ],
        "checkpoint.resume finds no checkpoint": [
            "curriculum.stage=2",
            "mapping.mode=online",
            "checkpoint.resume=true",
        ],
        "model.map_token.centroids=0 gives none": [
            "model.map_token.centroid_origin=extra/tcp_pose"
        ],
        "centroids=1 < model.task_embedding.num_tasks=2": [
            "model.map_token.centroids=1",
            "model.map_token.centroid_first=extra/task_id",
        ],
    }
    if not torch.cuda.is_available():
        cases["this machine has no CUDA device"] = ["optim.device=cuda"]
    for needle, overrides in cases.items():
        with pytest.raises(utils.ConfigError, match=re.escape(needle)):
            utils.check_config(tiny_cfg(*overrides))


@pytest.mark.parametrize("whole_group", [True, False], ids=["group", "main-only"])
def test_sigterm_saves_the_run_and_resume_finishes_it(tmp_path, whole_group):
    """A scheduler's stop (SIGTERM to the run, or to its whole process group, workers included)
    saves the last whole iteration and exits 143; checkpoint.resume=true then finishes the run
    with no duplicated log rows."""
    import os
    import signal

    script = recipe_helpers.recipe_dir("ppo") / "ppo.py"
    long = [
        *TINY,
        "collector.total_frames=400",
        "checkpoint.interval=1000",
        "checkpoint.resume=true",
    ]
    cmd = [sys.executable, str(script), f"hydra.run.dir={tmp_path}", *long]
    env = {**os.environ, "HYDRA_FULL_ERROR": "1"}
    proc = subprocess.Popen(
        cmd,
        cwd=recipe_helpers.ROOT,
        env=env,
        start_new_session=True,
        text=True,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    try:
        deadline = time.time() + 240
        while time.time() < deadline and proc.poll() is None:
            if list(tmp_path.glob("ppo_logging/*/scalars/train/loss_objective.csv")):
                break
            time.sleep(0.2)
        assert proc.poll() is None, proc.stderr.read()[-3000:]
        if whole_group:
            os.killpg(proc.pid, signal.SIGTERM)
        else:
            proc.send_signal(signal.SIGTERM)
        _, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 128 + signal.SIGTERM, stderr[-3000:]
    stopped = final_state(tmp_path)
    assert 1 <= stopped["iteration"] < 10 and not stopped["final"]
    assert stopped["collected_frames"] == 40 * stopped["iteration"]
    subprocess.run(
        cmd, cwd=recipe_helpers.ROOT, env=env, check=True, capture_output=True, timeout=300
    )
    done = final_state(tmp_path)
    assert done["final"] and done["collected_frames"] == 400
    steps = [int(r.split(",")[0]) for r in csv_rows(tmp_path, "train/loss_objective")]
    assert steps == list(range(40, 440, 40))  # every batch logged once


def test_online_mapping_env_drops_the_images_it_consumed():
    """With online mapping on camera observations, depth and segmentation feed the map and are then
    left out of the env's output (so of every collected batch); RGB stays for the policy."""
    cfg = tiny_cfg(
        "curriculum.stage=2", "mapping.mode=online", "env.obs_mode=rgb+depth+segmentation"
    )
    env = env_factory(cfg, "train")()
    try:
        keys = [k for k in env.observation_spec.keys(True, True) if k[0] == "sensor_data"]
        assert keys and all(k[-1] not in ("depth", "segmentation") for k in keys), keys
        assert any(k[-1] == "rgb" for k in keys)
        td = env.rollout(5)  # T = 5: one update from the step's depth and segmentation
        map_transform = next(t for t in env.transform if type(t).__name__ == "LatentMapTransform")
        assert map_transform.num_updates == 1 and td["next", "map", "mask"][-1].any()
        collected = list(td["next", "sensor_data"].keys(True, True))
        assert collected and all(k[-1] not in ("depth", "segmentation") for k in collected)
    finally:
        env.close()
