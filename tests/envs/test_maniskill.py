"""ManiSkillEnv: specs, batching through TorchRL, resets, on-demand cameras and the clear-error paths."""

import os
import subprocess
import sys

import pytest
import sapien
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.envs import ParallelEnv, SerialEnv
from torchrl.envs.utils import check_env_specs

from sbp_rl.envs import ManiSkillEnv, MissingAssetError, NoRenderDeviceError

pytestmark = pytest.mark.maniskill

CAM = "base_camera"
SMALL_CAMERA = {"sensor_configs": {"width": 64, "height": 64}}


def make_state_env():
    return ManiSkillEnv("PickCube-v1", obs_mode="state", sim_backend="cpu")


def make_rgbd_env():
    return ManiSkillEnv("PickCube-v1", obs_mode="rgbd", sim_backend="cpu", **SMALL_CAMERA)


@pytest.mark.parametrize("make", [make_state_env, make_rgbd_env], ids=["state", "rgbd"])
def test_check_env_specs_single(make):
    env = make()
    try:
        assert env.batch_size == torch.Size([])
        check_env_specs(env, seed=0)
        td = env.reset()
        if env.obs_mode == "state":
            assert td["observation"].shape == (42,)
        else:
            assert td["agent", "qpos"].shape == (9,)
            assert td["sensor_data", CAM, "rgb"].shape == (64, 64, 3)
            assert td["sensor_data", CAM, "rgb"].dtype == torch.uint8
            assert td["sensor_data", CAM, "depth"].dtype == torch.int16
            assert td["sensor_param", CAM, "intrinsic_cv"].shape == (3, 3)
            assert td["sensor_param", CAM, "extrinsic_cv"].shape == (3, 4)
            assert td["sensor_param", CAM, "cam2world_gl"].shape == (4, 4)
        assert td["success"].dtype == torch.bool and td["is_grasped"].dtype == torch.bool
    finally:
        env.close()


@pytest.mark.parametrize("make", [make_state_env, make_rgbd_env], ids=["state", "rgbd"])
def test_check_env_specs_serial(make):
    env = SerialEnv(2, make)
    try:
        check_env_specs(env, seed=0)
        assert env.batch_size == torch.Size([2])
    finally:
        env.close()


@pytest.mark.parametrize("make", [make_state_env, make_rgbd_env], ids=["state", "rgbd"])
def test_check_env_specs_parallel(make):
    env = ParallelEnv(2, make, mp_start_method="spawn")
    try:
        check_env_specs(env, seed=0)
        rollout = env.rollout(5, break_when_any_done=False)
        assert rollout.batch_size == torch.Size([2, 5])
    finally:
        env.close()


def test_truncation_and_reward_shapes():
    env = make_state_env()
    try:
        env.set_seed(0)
        rollout = env.rollout(60, break_when_any_done=False)
        # PickCube-v1 truncates at 50 steps; a random policy never succeeds that fast.
        truncated = rollout["next", "truncated"].squeeze(-1)
        assert truncated.nonzero().flatten().tolist() == [49]
        assert rollout["next", "reward"].shape == (60, 1)
        assert (
            rollout["next", "done"]
            == (rollout["next", "terminated"] | rollout["next", "truncated"])
        ).all()
    finally:
        env.close()


def test_seeded_rollouts_are_reproducible():
    env = make_state_env()
    try:
        actions = torch.linspace(-1, 1, 8).expand(20, 8)
        runs = []
        for _ in range(2):
            env.set_seed(3)
            td = env.reset()
            obs = []
            for a in actions:
                td["action"] = a
                td = env.step(td)["next"]
                obs.append(td["observation"])
            runs.append(torch.stack(obs))
        torch.testing.assert_close(runs[0], runs[1])
        env.set_seed(4)
        assert not torch.allclose(env.reset()["observation"], runs[0][0])
    finally:
        env.close()


def test_collector_rollout():
    collector = Collector(make_state_env, policy=None, frames_per_batch=60, total_frames=120)
    try:
        batches = list(collector)
    finally:
        collector.shutdown()
    assert len(batches) == 2
    for batch in batches:
        assert batch.batch_size == torch.Size([60])
        assert batch["next", "observation"].shape == (60, 42)
        assert batch["action"].abs().max() <= 1
    # 120 frames of 50-step episodes: exactly two truncations, after which the collector reset the env.
    truncated = torch.cat([b["next", "truncated"] for b in batches]).squeeze(-1)
    assert truncated.nonzero().flatten().tolist() == [49, 99]
    steps = torch.cat([b["collector", "traj_ids"] for b in batches])
    assert steps.unique().numel() == 3


def test_multisync_collector_one_env_per_worker():
    collector = MultiSyncCollector(
        [make_state_env] * 2, policy=None, frames_per_batch=40, total_frames=80
    )
    try:
        batches = list(collector)
    finally:
        collector.shutdown()
    assert sum(b.numel() for b in batches) == 80
    assert all(torch.isfinite(b["next", "observation"]).all() for b in batches)


def test_partial_reset_touches_only_masked_env():
    env = SerialEnv(2, make_state_env)
    try:
        env.set_seed(0)
        td = env.reset()
        first = td["observation"].clone()
        for _ in range(5):
            td["action"] = torch.ones(2, 8)
            td = env.step(td)["next"]
        moved = td["observation"].clone()
        assert not torch.allclose(moved, first)
        td["_reset"] = torch.tensor([[True], [False]])
        after = env.reset(td)["observation"]
        torch.testing.assert_close(after[1], moved[1])  # env 1 untouched
        assert not torch.allclose(after[0], moved[0])  # env 0 reset
        # env 0 is back at a start pose: its joint velocities are zero again.
        assert after[0, 9:18].abs().max() < 1e-5 < moved[0, 9:18].abs().max()
    finally:
        env.close()


def test_render_cameras_match_rgbd_mode():
    state = ManiSkillEnv("PickCube-v1", obs_mode="state", sim_backend="cpu", **SMALL_CAMERA)
    rgbd = ManiSkillEnv(
        "PickCube-v1", obs_mode="rgb+depth+segmentation", sim_backend="cpu", **SMALL_CAMERA
    )
    try:
        for env in (state, rgbd):
            env.set_seed(5)
        observed = rgbd.reset()
        state.reset()
        rendered = state.render_cameras()
        assert rendered.batch_size == state.batch_size
        for name in ("rgb", "depth", "segmentation"):
            a, b = observed["sensor_data", CAM, name], rendered["sensor_data", CAM, name]
            assert a.dtype == b.dtype and a.shape == b.shape
            assert torch.equal(a, b), name
        for name in ("intrinsic_cv", "extrinsic_cv", "cam2world_gl"):
            torch.testing.assert_close(
                observed["sensor_param", CAM, name], rendered["sensor_param", CAM, name]
            )
        # The robot is visible, and its ids are those of its links.
        seg = rendered["sensor_data", CAM, "segmentation"].long()
        robot = torch.isin(seg, state.robot_segmentation_ids)
        assert 0 < robot.float().mean() < 0.5
        names = state.segmentation_names
        assert all(names[int(i)].startswith("panda") for i in state.robot_segmentation_ids)
        cube_id = next(i for i, n in names.items() if n == "cube")
        assert cube_id not in state.robot_segmentation_ids.tolist() and (seg == cube_id).any()
    finally:
        state.close()
        rgbd.close()


def test_a_capture_requested_ahead_is_the_frame_render_cameras_would_take():
    ahead, plain = (
        ManiSkillEnv("PickCube-v1", obs_mode="state", sim_backend="cpu", **SMALL_CAMERA)
        for _ in range(2)
    )
    rgbd = ManiSkillEnv(
        "PickCube-v1", obs_mode="rgb+depth+segmentation", sim_backend="cpu", **SMALL_CAMERA
    )
    captures = []
    for env in (ahead, plain, rgbd):
        capture = env.unwrapped.capture_sensor_data
        env.unwrapped.capture_sensor_data = lambda c=capture, e=env: captures.append(e) or c()
    try:
        for env in (ahead, plain, rgbd):
            env.set_seed(3)
            env.reset()

        def step(*envs, action=None):
            for env in envs:
                a = torch.linspace(-0.5, 0.5, 8) if action is None else action
                env.step(TensorDict(action=a))

        def assert_same_frames(a, b):
            assert set(a.keys(True, True)) == set(b.keys(True, True))
            for key in a.keys(True, True):
                assert torch.equal(a[key], b[key]), key

        capture = ahead.request_camera_capture()
        assert capture.status == "requested" and ahead.request_camera_capture() is capture
        captures.clear()
        step(ahead, plain)
        assert captures == [ahead] and capture.status == "rendering"  # right after the physics
        assert_same_frames(capture.frames(), plain.render_cameras())
        assert captures == [ahead, plain] and capture.status == "done"  # only collected

        # Collected steps later, the frames are still those of the step they were taken at,
        # however the robot and the camera moved since, and a second capture does not
        # overwrite the first.
        first = ahead.request_camera_capture()
        step(ahead, plain)
        taken = plain.render_cameras()
        for env in (ahead, plain):
            camera = env.unwrapped.scene.sensors[CAM].camera
            pose = camera.get_local_pose()
            camera.set_local_pose(sapien.Pose(pose.sp.p + [0.05, 0.0, 0.02], pose.sp.q))
        step(ahead, plain, action=torch.ones(8))
        second = ahead.request_camera_capture()
        step(ahead, plain, action=-torch.ones(8))
        assert first.status == "done"  # collected before the second capture started
        assert_same_frames(first.frames(), taken)
        assert_same_frames(second.frames(), plain.render_cameras())
        for name in ("extrinsic_cv", "cam2world_gl"):  # the poses of each capture's own step
            a = first.frames()["sensor_param", CAM, name]
            assert not torch.equal(a, second.frames()["sensor_param", CAM, name])
        assert not torch.equal(
            first.frames()["sensor_data", CAM, "rgb"], second.frames()["sensor_data", CAM, "rgb"]
        )

        # An uncollected capture survives a render_cameras() call; a reset drops it.
        kept = ahead.request_camera_capture()
        step(ahead, plain)
        taken = plain.render_cameras()
        ahead.render_cameras()
        assert_same_frames(kept.frames(), taken)
        dropped = ahead.request_camera_capture()
        step(ahead)
        ahead.reset()
        assert dropped.status == "dropped"
        with pytest.raises(RuntimeError, match="reset or closed"):
            dropped.frames()
        with pytest.raises(RuntimeError, match="has not run the step"):
            ahead.request_camera_capture().frames()

        captures.clear()
        ahead.request_camera_capture()  # nobody holds it: never rendered
        step(ahead)
        assert captures == []

        assert rgbd.request_camera_capture() is None  # it renders every step anyway
        captures.clear()
        step(rgbd)
        assert captures == [rgbd]
    finally:
        for env in (ahead, plain, rgbd):
            env.close()


def test_bad_arguments_fail_clearly():
    with pytest.raises(ValueError, match="one env per process"):
        ManiSkillEnv("PickCube-v1", num_envs=2, sim_backend="cpu")
    with pytest.raises(ValueError, match="did you mean"):
        ManiSkillEnv("PickCub-v1", sim_backend="cpu")
    with pytest.raises(ValueError, match="sim_backend"):
        ManiSkillEnv("PickCube-v1", sim_backend="tpu")
    with pytest.raises(KeyError, match="not in PickCube-v1's info"):
        ManiSkillEnv("PickCube-v1", sim_backend="cpu", info_keys=["nope"])


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the error raised without CUDA")
def test_gpu_without_cuda_fails_clearly():
    with pytest.raises(RuntimeError, match="needs a CUDA device"):
        ManiSkillEnv("PickCube-v1", num_envs=4, sim_backend="gpu")


@pytest.mark.parametrize("env_id", ["PickSingleYCB-v1", "ReplicaCAD_SceneManipulation-v1"])
def test_missing_assets_raise_instead_of_prompting(env_id, tmp_path, monkeypatch):
    from mani_skill.utils import assets

    # Whatever is on this machine, make ManiSkill see an empty asset directory.
    monkeypatch.setattr(assets, "is_data_source_downloaded", lambda *_: False)
    monkeypatch.setenv("MS_ASSET_DIR", str(tmp_path))
    with pytest.raises(MissingAssetError, match="MS_ASSET_DIR") as err:
        ManiSkillEnv(env_id, sim_backend="cpu")
    assert env_id in str(err.value)


def test_no_vulkan_device_names_the_setup_script():
    code = (
        "from sbp_rl.envs import ManiSkillEnv, NoRenderDeviceError\n"
        "try:\n"
        "    ManiSkillEnv('PickCube-v1', obs_mode='rgbd', sim_backend='cpu')\n"
        "except NoRenderDeviceError as e:\n"
        "    print('NoRenderDeviceError:', e)\n"
    )
    env = dict(os.environ, VK_ICD_FILENAMES="/nonexistent/icd.json")
    out = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120
    )
    assert "NoRenderDeviceError:" in out.stdout, out.stderr[-2000:]
    assert "scripts/setup.sh" in out.stdout
    assert NoRenderDeviceError.__mro__[1] is RuntimeError


@pytest.mark.gpu
def test_gpu_batched_env_specs_and_partial_reset():
    env = ManiSkillEnv("PickCube-v1", num_envs=4, obs_mode="state", sim_backend="gpu")
    try:
        assert env.batch_size == torch.Size([4]) and env.device.type == "cuda"
        check_env_specs(env, seed=0)
        td = env.reset()
        for _ in range(3):
            td["action"] = torch.ones(4, 8, device=env.device)
            td = env.step(td)["next"]
        moved = td["observation"].clone()
        td["_reset"] = torch.tensor([[True], [False], [True], [False]], device=env.device)
        after = env.reset(td)["observation"]
        torch.testing.assert_close(after[[1, 3]], moved[[1, 3]])
        assert not torch.allclose(after[[0, 2]], moved[[0, 2]])
    finally:
        env.close()


def test_camera_matrices_are_not_shared_with_the_simulator():
    env = make_rgbd_env()
    try:
        td = env.reset()
        k = td["sensor_param", CAM, "intrinsic_cv"].clone()
        td["sensor_param", CAM, "intrinsic_cv"].zero_()  # e.g. a collector's in-place reset
        td["action"] = torch.zeros(8)
        nxt = env.step(td)["next"]
        torch.testing.assert_close(nxt["sensor_param", CAM, "intrinsic_cv"], k)
        rendered = env.render_cameras()["sensor_param", CAM, "intrinsic_cv"]
        rendered.zero_()
        torch.testing.assert_close(env.render_cameras()["sensor_param", CAM, "intrinsic_cv"], k)
    finally:
        env.close()
