"""LatentMapTransform on a real ManiSkillEnv: on-demand cameras in state mode, robot pixels left out."""

import pytest
import torch
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs

from sbp_rl.envs import ManiSkillEnv
from sbp_rl.modules.encoders.patch import OracleSemanticEncoder
from sbp_rl.modules.latent_map.decoder import LatentDecoder
from sbp_rl.modules.latent_map.grid_config import GridConfig
from sbp_rl.transforms import LatentMapTransform

pytestmark = pytest.mark.maniskill

GRID = GridConfig((-0.6, -0.6, -0.05), (0.6, 0.6, 0.6), (0.2, 0.1), 8, False, None)


def make(obs_mode: str, **kwargs) -> TransformedEnv:
    base = ManiSkillEnv(
        "PickCube-v1",
        obs_mode=obs_mode,
        sim_backend="cpu",
        sensor_configs={"width": 64, "height": 64},
    )
    encoder = OracleSemanticEncoder.from_segmentation_id_map(
        base.unwrapped.segmentation_id_map, patch_size=8
    )
    torch.manual_seed(0)
    decoder = LatentDecoder(16, encoder.embed_dim, hidden_dim=32)
    transform = LatentMapTransform(
        GRID,
        decoder,
        encoder,
        cameras=["base_camera"],
        update_every=2,
        steps_per_update=3,
        **kwargs,
    )
    return TransformedEnv(base, transform)


def test_state_mode_renders_on_demand_and_maps_the_scene():
    env = make("state")
    try:
        calls = []  # the renders (ahead of an update step, or on demand)
        u = env.base_env.unwrapped
        capture = u.capture_sensor_data
        u.capture_sensor_data = lambda: calls.append(1) or capture()
        check_env_specs(env, seed=0)
        calls.clear()
        env.set_seed(0)
        td = env.reset()
        assert not td["map", "mask"].any()
        for step in range(1, 7):
            td["action"] = torch.zeros(8)
            td = env.step(td)["next"]
            assert len(calls) == step // 2  # one capture per update step, none in between
        mask, coords = td["map", "mask"], td["map", "coords"]
        assert mask.sum() > 20
        # The camera looks at the table from the front: what it mapped lies on or above the table top.
        assert coords[mask][:, 2].min() > -0.05 - 1e-6
        assert td["map", "latent"][mask].abs().sum() > 0 and not td["map", "latent"].requires_grad
    finally:
        env.close()


def test_rgbd_mode_uses_observed_frames_and_leaves_the_robot_out():
    env = make("rgb+depth+segmentation")
    try:
        env.base_env.render_cameras = None  # the frames must come from the observation
        env.set_seed(0)
        td = env.reset()
        robot = env.base_env.robot_segmentation_ids
        seg = td["sensor_data", "base_camera", "segmentation"].long()
        assert torch.isin(seg, robot).any()  # the robot is in view...
        assert torch.equal(env.transform._exclude_ids(), robot.cpu())  # ...and excluded by default
        for _ in range(2):
            td["action"] = torch.zeros(8)
            td = env.step(td)["next"]
        assert td["map", "mask"].any() and env.transform.num_updates == 1
    finally:
        env.close()


def test_a_delayed_update_maps_the_frame_of_its_own_step():
    exact, delayed = make("state"), make("state", update_delay=2)
    try:
        out = {}
        for name, env in (("exact", exact), ("delayed", delayed)):
            env.set_seed(0)
            td, out[name] = env.reset(), []
            for step in range(8):  # the arm moves: every frame differs
                td["action"] = torch.full((8,), 0.3 if step < 4 else -0.3)
                td = env.step(td)["next"]
                out[name].append(td["map", "latent"])
        for step in range(2, 8):  # the frame of step s, fitted at step s + 2
            assert torch.equal(out["delayed"][step], out["exact"][step - 2]), step
        assert not torch.equal(out["exact"][3], out["exact"][5])
    finally:
        exact.close()
        delayed.close()


@pytest.mark.parametrize("exclude", ["robot", None])
def test_no_target_holds_the_robot_unless_asked(exclude):
    env = make("rgb+depth+segmentation", exclude_ids=exclude)
    try:
        env.set_seed(0)
        frames = env.reset().unsqueeze(0)
        _, targets, valid = env.transform._dataset(frames, torch.tensor([0]))
        encoder = env.transform.encoder
        robot_rows = encoder.row_of_id[env.base_env.robot_segmentation_ids.cpu()].unique()
        others = [r for r in range(encoder.table.shape[0]) if r not in robot_rows.tolist()]
        basis = torch.linalg.qr(encoder.table[others].T).Q  # the scene's names, robot's left out
        kept = targets[valid]
        robot_share = (kept - kept @ basis @ basis.T).norm(dim=-1)
        if exclude == "robot":  # every target pooled over non-robot pixels only
            assert robot_share.max() < 1e-4
        else:  # the arm in view puts its links' names into the targets
            assert robot_share.max() > 0.5
    finally:
        env.close()


def test_updates_take_k_steps_and_pause_while_the_env_grasps():
    env = make("state")  # update_every=2, steps_per_update=3
    try:
        t, agent = env.transform, env.base_env.unwrapped.agent
        env.set_seed(0)
        td = env.reset()
        for _ in range(2):
            td["action"] = torch.zeros(8)
            td = env.step(td)["next"]
        step = t._optim.state[t.grid.table]["step"]
        assert t.num_updates == 1 and int(step.max()) == 3  # K = 3 Adam steps on the touched rows
        agent.is_grasping = lambda obj, **kwargs: torch.ones(1, dtype=torch.bool)
        for _ in range(4):
            td["action"] = torch.zeros(8)
            td = env.step(td)["next"]
            assert bool(td["is_grasped"])  # ManiSkill's evaluate() reports the grasp...
        assert t.num_updates == 1  # ...and no update is built from its frames
    finally:
        env.close()
