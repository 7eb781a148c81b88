"""sbp-rl's ManiSkill tasks: build, seeded resets, reward range, success logic, splits, out-of-view starts."""

import math

import gymnasium as gym
import numpy as np
import pytest
import sapien
import torch
from torchrl.envs.utils import check_env_specs

import sbp_rl.envs.tasks  # noqa: F401  (registers the tasks)
from sbp_rl.envs.tasks import OutOfViewPickEnv, SequentialPickPlaceEnv
from sbp_rl.envs.tasks.scene_splits import (
    FURNITURE,
    GOAL_JITTER,
    HELD_OUT_GOALS,
    NOVEL_GOAL_DISTANCE,
    NUM_START_POSES,
    ROOM_SPLITS,
    TABLETOP_NUM_SCENES,
    nearest_training_goal,
    room_layout,
    room_split_ids,
    tabletop_scene_set,
)

SPP = "SequentialPickPlace-v1"
OOVP = "OutOfViewPick-v1"


@pytest.fixture(scope="module")
def spp():
    env = gym.make(SPP, obs_mode="state_dict", sim_backend="cpu", reward_mode="normalized_dense")
    yield env
    env.close()


@pytest.fixture(scope="module")
def oovp():
    env = gym.make(OOVP, obs_mode="state_dict", sim_backend="cpu", reward_mode="normalized_dense")
    yield env
    env.close()


# --------------------------------------------------------------------------------------------- #
# Scene splits (no simulation)
# --------------------------------------------------------------------------------------------- #
def test_tabletop_split_sizes_and_disjoint():
    train, ood = tabletop_scene_set("train"), tabletop_scene_set("ood")
    assert (
        (len(train), len(ood))
        == (TABLETOP_NUM_SCENES["train"], TABLETOP_NUM_SCENES["ood"])
        == (100, 20)
    )
    # by construction: training baskets stand beside the workspace, OOD baskets in its middle
    assert (np.abs(train.basket[:, 1]) >= 0.15).all()
    assert (np.abs(ood.basket[:, 1]) <= 0.07).all()

    def flat(s):
        return np.concatenate(
            [s.basket, s.targets.reshape(len(s), -1), s.clutter.reshape(len(s), -1)], 1
        )

    dist = np.linalg.norm(flat(train)[:, None] - flat(ood)[None], axis=-1)
    assert dist.min() > 0.1
    # every arrangement is distinct within a split, too
    d_train = np.linalg.norm(flat(train)[:, None] - flat(train)[None], axis=-1) + np.eye(100) * 10
    assert d_train.min() > 0.05


def test_tabletop_val_and_test_goals_are_novel():
    train = tabletop_scene_set("train")
    for split in ("val", "test"):
        held_out = tabletop_scene_set(split)
        assert len(held_out) == TABLETOP_NUM_SCENES[split] == 20
        assert (np.abs(held_out.basket[:, 1]) <= 0.07).all()
        # brute force over every pair, the same object only: at least the success radius apart
        for target in (0, 1):
            d = np.linalg.norm(
                held_out.targets[:, None, target, :2] - train.targets[None, :, target, :2], axis=-1
            )
            assert d.min() >= NOVEL_GOAL_DISTANCE
            np.testing.assert_allclose(nearest_training_goal(split)[:, target], d.min(1))
        # each target lies at one of its held-out places, and both places are used
        for target in (0, 1):
            places = np.asarray(HELD_OUT_GOALS[split][target])
            d = np.linalg.norm(held_out.targets[:, None, target, :2] - places[None], axis=-1)
            assert (d.min(1) <= GOAL_JITTER + 1e-9).all()
            assert set(d.argmin(1)) == {0, 1}
    # validation and test draw each object at different places
    for target in (0, 1):
        assert not set(HELD_OUT_GOALS["val"][target]) & set(HELD_OUT_GOALS["test"][target])
    # the OOD split's goals are drawn like the training ones: many lie within the success radius
    assert (nearest_training_goal("ood") < NOVEL_GOAL_DISTANCE).mean() > 0.3


def test_tabletop_split_is_seeded():
    from sbp_rl.envs.tasks.scene_splits import _tabletop_scene_set

    first = tabletop_scene_set("train")
    _tabletop_scene_set.cache_clear()
    again = tabletop_scene_set("train")
    np.testing.assert_array_equal(first.targets, again.targets)
    assert not first.basket.flags.writeable
    with pytest.raises(ValueError, match="split must be one of"):
        tabletop_scene_set("bogus")


def test_room_layouts_train_ood_differ():
    assert room_split_ids("train") == (0,) and room_split_ids("ood") == (1,)
    assert len(room_split_ids("pretrain")) == 16
    train, ood = room_layout(0), room_layout(1)
    assert FURNITURE[train.target_furniture].name == "dining table"
    assert FURNITURE[ood.target_furniture].name == "kitchen counter"
    assert np.linalg.norm(train.furniture[:, :2] - ood.furniture[:, :2], axis=1).max() > 1.0
    assert np.linalg.norm(train.target[:2] - ood.target[:2]) > 1.0
    for lay in (room_layout(i) for ids in ROOM_SPLITS.values() for i in ids):
        boxes = lay.footprints()
        # furniture inside the room, start poses far from the target and off the furniture
        assert (np.abs(boxes) <= 3.0 + 1e-6).all()
        d = np.linalg.norm(lay.start_poses[:, :2] - lay.target[:2], axis=1)
        assert (d >= 2.2).all()
        for x0, y0, x1, y1 in boxes:
            inside = (lay.start_poses[:, 0] > x0 - 0.3) & (lay.start_poses[:, 0] < x1 + 0.3)
            inside &= (lay.start_poses[:, 1] > y0 - 0.3) & (lay.start_poses[:, 1] < y1 + 0.3)
            assert not inside.any()
    with pytest.raises(ValueError, match="layout_id"):
        room_layout(99)


# --------------------------------------------------------------------------------------------- #
# SequentialPickPlace-v1
# --------------------------------------------------------------------------------------------- #
def _state(env):
    return env.unwrapped.get_state().clone()


@pytest.mark.maniskill
def test_spp_builds_with_semantic_names(spp):
    obs, info = spp.reset(seed=0)
    u = spp.unwrapped
    assert isinstance(u, SequentialPickPlaceEnv)
    names = {v.name for v in u.segmentation_id_map.values()}
    assert {"red cube", "blue cylinder", "basket", "yellow box", "gray box", "green box"} <= names
    extra = obs["extra"]
    for key in ("success", "stage", "is_grasped", "scene_id", "task_id"):
        assert key in extra and key in info
    assert extra["is_grasped"].dtype == torch.bool and extra["task_id"].dtype == torch.int64
    assert int(extra["stage"][0]) == 0 and not bool(extra["success"][0])
    assert 0 <= int(extra["scene_id"][0]) < 100 and int(extra["task_id"][0]) in (0, 1)
    assert list(u._sensors) == ["hand_camera"]


@pytest.mark.maniskill
def test_spp_seeded_reset_is_deterministic(spp):
    spp.reset(seed=7)
    s1, ids1 = _state(spp), spp.unwrapped.evaluate()["scene_id"].clone()
    spp.reset(seed=11)
    s2 = _state(spp)
    spp.reset(seed=7)
    torch.testing.assert_close(_state(spp), s1)
    assert spp.unwrapped.evaluate()["scene_id"].item() == ids1.item()
    assert not torch.allclose(s1, s2)


@pytest.mark.maniskill
def test_spp_scene_id_selects_the_arrangement(spp):
    s = tabletop_scene_set("train")
    _, info = spp.reset(seed=0, options={"scene_id": 42})
    u = spp.unwrapped
    assert int(info["scene_id"][0]) == 42
    np.testing.assert_allclose(u.basket.pose.p[0, :2].numpy(), s.basket[42, :2], atol=1e-5)
    np.testing.assert_allclose(u.red_cube.pose.p[0, :2].numpy(), s.targets[42, 0, :2], atol=1e-5)
    with pytest.raises(ValueError, match="scene_id"):
        spp.reset(seed=0, options={"scene_id": 100})
    with pytest.raises(ValueError, match="scene_id must be None or in"):
        gym.make(SPP, sim_backend="cpu", split="ood", scene_id=20)
    with pytest.raises(ValueError, match="split must be one of"):
        gym.make(SPP, sim_backend="cpu", split="bogus")
    with pytest.raises(ValueError, match="scene_id must be None or an integer, got 3.7"):
        gym.make(SPP, sim_backend="cpu", scene_id=3.7)  # not scene 3
    with pytest.raises(ValueError, match="scene_id must be None or an integer, got True"):
        gym.make(OOVP, sim_backend="cpu", scene_id=True)


@pytest.mark.maniskill
def test_spp_scene_ids_draws_every_episode_from_the_subset():
    env = gym.make(SPP, sim_backend="cpu", split="val", scene_ids=[3, 11])
    drawn = {int(env.reset(seed=k)[1]["scene_id"][0]) for k in range(12)}
    assert drawn == {3, 11}
    assert int(env.reset(seed=0, options={"scene_id": 5})[1]["scene_id"][0]) == 5  # a reset's own
    env.close()
    for bad, match in (
        ({"scene_ids": [3, 20]}, r"scene_ids \[20\] do not exist in split 'val'"),
        ({"scene_ids": []}, "non-empty list"),
        ({"scene_ids": [1.5]}, "got 1.5"),
        ({"scene_ids": [1], "scene_id": 1}, "not both"),
    ):
        with pytest.raises(ValueError, match=match):
            gym.make(SPP, sim_backend="cpu", split="val", **bad)


@pytest.mark.maniskill
def test_spp_reward_in_unit_interval(spp):
    spp.reset(seed=1)
    spp.action_space.seed(0)
    rewards = []
    for _ in range(25):
        _, r, _, _, _ = spp.step(spp.action_space.sample())
        rewards.append(float(r[0]))
    assert all(0.0 <= r <= 1.0 for r in rewards)
    assert max(rewards) > 0.0


def _put_in_basket(env, k, slot):
    """Teleport target k (0: cube, 1: cylinder) onto the basket floor, at slot -1 or +1."""
    u = env.unwrapped
    half = float(u._target_z[k])
    local = sapien.Pose(p=[slot * 0.035, 0.0, 0.008 + half + 0.002])
    u.targets[k].set_pose(u.basket.pose.sp * local)


def _hold(env, n=3):
    out = None
    for _ in range(n):
        out = env.step(np.zeros(env.action_space.shape, dtype=np.float32))
    return out


@pytest.mark.maniskill
def test_spp_scripted_success_in_order(spp):
    spp.reset(seed=3)
    u = spp.unwrapped
    first, second = (int(i) for i in u._order[0])
    _put_in_basket(spp, first, -1)
    obs, r, _, _, info = _hold(spp)
    assert int(info["stage"][0]) == 1 and not bool(info["success"][0])
    assert int(info["task_id"][0]) == second == int(obs["extra"]["task_id"][0])
    _put_in_basket(spp, second, 1)
    obs, r, terminated, _, info = _hold(spp)
    assert int(info["stage"][0]) == 2
    assert bool(info["success"][0]) and bool(obs["extra"]["success"][0]) and bool(terminated[0])
    torch.testing.assert_close(r, torch.ones(1))


@pytest.mark.maniskill
def test_spp_scripted_failures(spp):
    # wrong order: the second object first voids the episode
    spp.reset(seed=3)
    u = spp.unwrapped
    first, second = (int(i) for i in u._order[0])
    _put_in_basket(spp, second, 1)
    _hold(spp)
    _put_in_basket(spp, first, -1)
    _, r, _, _, info = _hold(spp)
    assert bool(info["wrong_order"][0]) and not bool(info["success"][0]) and float(r[0]) < 1.0
    # next to the basket, or held above its rim, is not in it
    spp.reset(seed=3)
    basket = u.basket.pose.sp
    u.targets[first].set_pose(basket * sapien.Pose(p=[0.0, 0.14, float(u._target_z[first])]))
    _, _, _, _, info = _hold(spp)
    assert int(info["stage"][0]) == 0
    u.targets[first].set_pose(basket * sapien.Pose(p=[0.0, 0.0, 0.2]))
    info = u.evaluate()
    assert int(info["stage"][0]) == 0 and not bool(info["success"][0])


@pytest.mark.maniskill
def test_spp_ood_split(spp):
    env = gym.make(SPP, obs_mode="state_dict", sim_backend="cpu", split="ood")
    try:
        _, info = env.reset(seed=0)
        assert 0 <= int(info["scene_id"][0]) < 20
        assert abs(float(env.unwrapped.basket.pose.p[0, 1])) <= 0.07 + 1e-6
    finally:
        env.close()


@pytest.mark.maniskill
def test_spp_wrist_camera_is_the_only_view():
    env = gym.make(
        SPP,
        obs_mode="rgb+segmentation",
        sim_backend="cpu",
        sensor_configs={"width": 64, "height": 64},
    )
    try:
        obs, _ = env.reset(seed=0)
        assert list(obs["sensor_data"]) == ["hand_camera"]
        assert obs["sensor_data"]["hand_camera"]["rgb"].shape == (1, 64, 64, 3)
        # the camera housing's 425k-triangle mesh is hidden (and stays hidden after a reconfigure)
        u = env.unwrapped
        env.reset(seed=1, options={"reconfigure": True})
        for obj in u.agent.robot.links_map["camera_link"]._objs:
            body = obj.entity.find_component_by_type(sapien.render.RenderBodyComponent)
            assert body.visibility == 0.0
    finally:
        env.close()


# --------------------------------------------------------------------------------------------- #
# OutOfViewPick-v1
# --------------------------------------------------------------------------------------------- #
@pytest.mark.maniskill
def test_oovp_builds(oovp):
    obs, info = oovp.reset(seed=0)
    u = oovp.unwrapped
    assert isinstance(u, OutOfViewPickEnv)
    names = {v.name for v in u.segmentation_id_map.values()}
    assert {
        "red cube",
        "dining table",
        "side table",
        "kitchen counter",
        "bookshelf",
        "ground",
    } <= names
    for key in ("success", "is_grasped", "scene_id", "task_id"):
        assert key in obs["extra"] and key in info
    assert int(obs["extra"]["scene_id"][0]) == 0 and int(obs["extra"]["task_id"][0]) == 0
    assert list(u._sensors) == ["fetch_head"]


@pytest.mark.maniskill
def test_oovp_seeded_reset_and_start_pose(oovp):
    oovp.reset(seed=5)
    s1 = _state(oovp)
    oovp.reset(seed=6)
    oovp.reset(seed=5)
    torch.testing.assert_close(_state(oovp), s1)
    lay = room_layout(0)
    _, info = oovp.reset(seed=0, options={"start_index": 3})
    qpos = oovp.unwrapped.agent.robot.get_qpos()[0, :3].numpy()
    np.testing.assert_allclose(qpos, lay.start_poses[3], atol=1e-5)
    assert int(info["start_index"][0]) == 3
    with pytest.raises(ValueError, match="start_index"):
        oovp.reset(seed=0, options={"start_index": NUM_START_POSES})


@pytest.mark.maniskill
def test_oovp_reward_range_and_scripted_failure(oovp):
    oovp.reset(seed=2)
    oovp.action_space.seed(0)
    for _ in range(15):
        _, r, _, _, info = oovp.step(oovp.action_space.sample())
        assert 0.0 <= float(r[0]) <= 1.0
    # lifting the cube without a grasp is no success
    u = oovp.unwrapped
    p = u.target.pose.sp
    u.target.set_pose(sapien.Pose(p=p.p + np.array([0, 0, 0.2]), q=p.q))
    info = u.evaluate()
    assert float(info["lift"][0]) > 0.1 and not bool(info["success"][0])


@pytest.mark.maniskill
def test_oovp_ood_and_pretrain_layouts():
    env = gym.make(OOVP, obs_mode="state_dict", sim_backend="cpu", split="ood")
    try:
        _, info = env.reset(seed=0)
        assert int(info["scene_id"][0]) == 1
        np.testing.assert_allclose(
            env.unwrapped.target.pose.p[0].numpy(), room_layout(1).target[:3], atol=1e-4
        )
        _, info = env.reset(seed=0, options={"scene_id": 9})
        assert int(info["scene_id"][0]) == 9
    finally:
        env.close()
    with pytest.raises(ValueError, match="scene_id"):
        gym.make(OOVP, sim_backend="cpu", scene_id=18)


def _corners(center, half):
    offsets = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * half
    return center + offsets


@pytest.mark.maniskill
def test_oovp_target_out_of_first_view_for_every_training_start():
    env = gym.make(OOVP, obs_mode="segmentation", sim_backend="cpu")
    try:
        u = env.unwrapped
        for start in range(NUM_START_POSES):
            obs, _ = env.reset(seed=start, options={"start_index": start})
            seg = obs["sensor_data"]["fetch_head"]["segmentation"][0, ..., 0]
            assert int((seg == int(u.target.per_scene_id[0])).sum()) == 0, start
            # and not merely hidden: every corner of the cube projects behind or outside the image
            params = obs["sensor_param"]["fetch_head"]
            ext, K = params["extrinsic_cv"][0].numpy(), params["intrinsic_cv"][0].numpy()
            h, w = seg.shape
            for corner in _corners(u.target.pose.p[0].numpy(), 0.02):
                cam = ext @ np.append(corner, 1.0)
                if cam[2] <= 0:
                    continue
                px, py = (K @ cam)[:2] / cam[2]
                assert not (0 <= px < w and 0 <= py < h), (start, px, py)
            base = u.agent.robot.get_qpos()[0, :3].numpy()
            bearing = math.atan2(*(u.target.pose.p[0, :2].numpy() - base[:2])[::-1])
            assert abs(math.remainder(bearing - base[2], 2 * math.pi)) > math.radians(120)
    finally:
        env.close()


# --------------------------------------------------------------------------------------------- #
# Through sbp_rl.envs.ManiSkillEnv (TorchRL)
# --------------------------------------------------------------------------------------------- #
@pytest.mark.maniskill
@pytest.mark.parametrize("env_id", ["SequentialPickPlace-v1", "OutOfViewPick-v1"])
def test_check_env_specs_through_maniskill_env(env_id):
    from sbp_rl.envs import ManiSkillEnv

    env = ManiSkillEnv(env_id, obs_mode="state", sim_backend="cpu", reward_mode="normalized_dense")
    try:
        check_env_specs(env, seed=0)
        rollout = env.rollout(5)
        assert ((rollout["next", "reward"] >= 0) & (rollout["next", "reward"] <= 1)).all()
        assert rollout["next", "success"].dtype == torch.bool
    finally:
        env.close()


# --------------------------------------------------------------------------------------------- #
# GPU simulation (batched, partial resets)
# --------------------------------------------------------------------------------------------- #
@pytest.mark.gpu
@pytest.mark.maniskill
@pytest.mark.parametrize("env_id", [SPP, OOVP])
def test_gpu_batched_partial_reset(env_id):
    env = gym.make(
        env_id,
        num_envs=4,
        obs_mode="state_dict",
        sim_backend="physx_cuda",
        reward_mode="normalized_dense",
    )
    try:
        obs, info = env.reset(seed=0)
        assert obs["extra"]["scene_id"].shape == (4,)
        for _ in range(5):
            _, r, _, _, info = env.step(env.action_space.sample())
            assert ((r >= 0) & (r <= 1)).all()
        before = env.unwrapped.get_state().clone()
        env.reset(options={"env_idx": torch.tensor([1, 3], device=env.unwrapped.device)})
        after = env.unwrapped.get_state()
        torch.testing.assert_close(after[[0, 2]], before[[0, 2]])
    finally:
        env.close()


# --------------------------------------------------------------------------------------------- #
# MS-HAB adapter
# --------------------------------------------------------------------------------------------- #
def test_ms_hab_missing_assets_name_them(tmp_path, monkeypatch):
    from sbp_rl.envs import MissingAssetError
    from sbp_rl.envs.tasks import make_ms_hab_env

    monkeypatch.setenv("MS_ASSET_DIR", str(tmp_path))
    with pytest.raises(MissingAssetError) as err:
        make_ms_hab_env("tidy_house", "pick", "train")
    text = str(err.value)
    assert "ReplicaCAD" in text and "MS_ASSET_DIR" in text and str(tmp_path) in text
    assert "task_plans/tidy_house/pick/train/all.json" in text
    with pytest.raises(ValueError, match="task must be one of"):
        make_ms_hab_env("clean_kitchen")


def test_ms_hab_without_the_package_says_so(tmp_path, monkeypatch):
    from sbp_rl.envs.tasks import ms_hab

    monkeypatch.setenv("MS_ASSET_DIR", str(tmp_path))
    for path in ms_hab.ms_hab_paths("set_table", "pick", "val").values():
        path.parent.mkdir(parents=True, exist_ok=True)
        path.touch() if path.suffix else path.mkdir(exist_ok=True)
    monkeypatch.setitem(__import__("sys").modules, "mshab", None)  # import of mshab fails
    with pytest.raises(ImportError, match="mshab"):
        ms_hab.ms_hab_env_kwargs("set_table", "pick", "val")


def test_grasps_are_asked_only_within_reach_of_the_tcp():
    """``grasped_objects`` asks ManiSkill's (costly) ``is_grasping`` only for objects some TCP is
    near, and reports the far ones as not held; near ones keep its answer, per sub-env."""
    from types import SimpleNamespace

    from sbp_rl.envs.tasks._grasp import GRASP_REACH, grasped_objects

    asked = []

    def is_grasping(obj):
        asked.append(obj.name)
        return torch.tensor([True, False, True])

    tcp = torch.zeros(3, 3)
    agent = SimpleNamespace(tcp_pose=SimpleNamespace(p=tcp), is_grasping=is_grasping)

    def obj(name, xs):
        p = torch.tensor([[x, 0.0, 0.0] for x in xs])
        return SimpleNamespace(name=name, pose=SimpleNamespace(p=p))

    near = obj("near", [0.05, 0.05, GRASP_REACH + 0.01])  # the third sub-env's is out of reach
    far = obj("far", [0.5, 0.6, 0.7])
    held = grasped_objects(agent, [near, far])
    assert asked == ["near"]
    assert held.tolist() == [[True, False], [False, False], [False, False]]
