"""LatentMapTransform: TorchRL's transform contract, then Algorithm 1's semantics one by one."""

import copy

import pytest
import torch
from tensordict import TensorDict
from torchrl.collectors import MultiSyncCollector
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.envs import Compose, ParallelEnv, SerialEnv, StepCounter, TransformedEnv
from torchrl.envs.utils import check_env_specs

from sbp_rl.modules.latent_map.decoder import LatentDecoder
from sbp_rl.modules.latent_map.grid_config import GridConfig
from sbp_rl.modules.latent_map.hash_grid import HashGridMap
from sbp_rl.transforms import LatentMapTransform
from tests.mocks import BOX, CAM, FLOOR, ROBOT, MockRGBDEnv, SegmentationPatchEncoder

CONFIG = GridConfig((-0.5, -0.5, -0.1), (1.0, 0.5, 0.7), (0.2, 0.1), 4, False, None)
K, T = 20, 5
NO_GRASP = torch.tensor([-1.0, 0.0])
GRASP = torch.tensor([1.0, 0.0])


def make_decoder(seed=0):
    torch.manual_seed(seed)
    return LatentDecoder(CONFIG.features_per_level * 2, 8, hidden_dim=16)


def make_transform(**kwargs):
    kwargs.setdefault("lr", 0.05)
    return LatentMapTransform(
        CONFIG, make_decoder(), SegmentationPatchEncoder(), cameras=[CAM], **kwargs
    )


def make_env(obs_mode="rgbd", batch_size=(), **kwargs):
    return TransformedEnv(
        MockRGBDEnv(batch_size=batch_size, obs_mode=obs_mode), make_transform(**kwargs)
    )


def make_state_env():
    return make_env("state")


def steps_of(t: LatentMapTransform) -> torch.Tensor:
    """Per-map number of optimiser steps taken (the largest row step count of each map)."""
    state = t._optim.state.get(t.grid.table)
    if not state:
        return torch.zeros(t.num_maps, dtype=torch.long)
    return state["step"].flatten(1).max(1).values.long()


def run(env, actions, td=None):
    """Step ``env`` with ``actions`` from a reset, or on from ``td``."""
    td = env.reset() if td is None else td
    out = []
    for a in actions:
        td["action"] = a.expand(*env.batch_size, 2)
        td = env.step(td)["next"]
        out.append(td)
    return out


# ---------------------------------------------------------------------- TorchRL's transform contract
class TestTransformContract:
    def test_single_trans_env_check(self):
        env = make_env()
        check_env_specs(env)
        td = env.reset()
        m = env.transform.num_vertices
        assert td["map", "coords"].shape == (m, 3)
        assert td["map", "latent"].shape == (m, 8)
        assert td["map", "mask"].dtype == torch.bool

    def test_serial_trans_env_check(self):
        env = SerialEnv(2, make_env)
        try:
            check_env_specs(env)
        finally:
            env.close()

    def test_parallel_trans_env_check(self):
        env = ParallelEnv(2, make_state_env, mp_start_method="fork")
        try:
            check_env_specs(env)
            r = env.rollout(T, lambda td: td.set("action", NO_GRASP.expand(2, 2)))
            assert r["next", "map", "mask"][:, -1].any(-1).all()  # each worker updated its own map
        finally:
            env.close()

    def test_trans_serial_env_check(self):
        env = TransformedEnv(SerialEnv(2, lambda: MockRGBDEnv(obs_mode="state")), make_transform())
        try:
            check_env_specs(env)
            assert env.transform.num_maps == 2
        finally:
            env.close()

    def test_trans_parallel_env_check(self):
        env = TransformedEnv(
            ParallelEnv(2, lambda: MockRGBDEnv(obs_mode="state"), mp_start_method="fork"),
            make_transform(),
        )
        try:
            check_env_specs(env)
            r = env.rollout(T, lambda td: td.set("action", NO_GRASP.expand(2, 2)))
            assert r["next", "map", "mask"][:, -1].any(-1).all()  # frames rendered in the workers
        finally:
            env.close()

    def test_transform_no_env(self):
        t = make_transform()
        with pytest.raises(NotImplementedError, match="replay"):
            t(TensorDict({}, []))

    def test_transform_compose(self):
        env = TransformedEnv(MockRGBDEnv(), Compose(StepCounter(), make_transform()))
        check_env_specs(env)
        out = run(env, [NO_GRASP] * T)
        assert out[-1]["step_count"].item() == T and out[-1]["map", "mask"].any()

    def test_transform_env(self):
        env = make_env()
        reset = env.reset()
        assert not reset["map", "mask"].any()  # a fresh map has observed nothing
        assert reset["map", "latent"].abs().sum() == 0
        out = run(env, [NO_GRASP] * T)
        assert not out[T - 2]["map", "mask"].any() and out[T - 1]["map", "mask"].any()
        assert not out[-1]["map", "latent"].requires_grad

    def test_transform_model(self):
        model = torch.nn.Sequential(make_transform())
        with pytest.raises(NotImplementedError, match="replay"):
            model(TensorDict({}, []))

    def test_transform_rb(self):
        rb = ReplayBuffer(storage=LazyTensorStorage(10), transform=make_transform())
        rb.extend(TensorDict({"x": torch.zeros(4)}, [4]))
        with pytest.raises(NotImplementedError, match="replay"):
            rb.sample(2)

    def test_transform_inverse(self):
        env = make_env()
        td = env.reset()
        td["action"] = NO_GRASP.clone()
        assert torch.equal(env.transform.inv(td.clone())["action"], NO_GRASP)


# ---------------------------------------------------------------------- Algorithm 1
def test_updates_exactly_every_T_steps_with_K_optimiser_steps():
    env = make_env()
    t = env.transform
    decoder_before = copy.deepcopy(t.decoder.state_dict())
    td = env.reset()
    tables = [t.grid.table.detach().clone()]
    for step in range(1, 3 * T + 1):
        td["action"] = NO_GRASP
        td = env.step(td)["next"]
        tables.append(t.grid.table.detach().clone())
        changed = not torch.equal(tables[-1], tables[-2])
        assert changed == (step % T == 0), step
        assert steps_of(t).item() == K * (step // T)
    for name, value in t.decoder.state_dict().items():
        assert torch.equal(value, decoder_before[name]), name  # frozen, bit-identical
    assert not any(p.requires_grad for p in t.decoder.parameters())


class _AutogradDecoder(torch.nn.Module):
    """The same function as a LatentDecoder, but not one: the transform fits it with autograd."""

    def __init__(self, decoder):
        super().__init__()
        self.decoder = decoder

    def forward(self, latents):
        return self.decoder(latents)


def test_hand_written_fit_equals_autograd_fit():
    # Two envs with different numbers of valid points (env 1 loses some to NaN depth), so the
    # per-map compaction of D_tau is exercised too.
    def make(wrap):
        decoder = make_decoder()
        transform = LatentMapTransform(
            CONFIG,
            _AutogradDecoder(decoder) if wrap else decoder,
            SegmentationPatchEncoder(),
            cameras=[CAM],
            lr=0.05,
        )
        env = TransformedEnv(MockRGBDEnv(batch_size=(2,), float_depth=True), transform)
        depth = torch.ones(2, 16, 16)
        depth[1, :6] = float("nan")
        env.base_env.depth_override = depth
        return env

    fast, slow = make(wrap=False), make(wrap=True)
    actions = [torch.stack([NO_GRASP, NO_GRASP])] * (2 * T)
    out_fast, out_slow = run(fast, actions), run(slow, actions)
    assert steps_of(fast.transform).tolist() == [2 * K, 2 * K]
    torch.testing.assert_close(fast.transform.grid.table, slow.transform.grid.table)
    state_fast = fast.transform._optim.state[fast.transform.grid.table]
    state_slow = slow.transform._optim.state[slow.transform.grid.table]
    for key in ("exp_avg", "exp_avg_sq", "step"):
        torch.testing.assert_close(state_fast[key], state_slow[key])
    torch.testing.assert_close(out_fast[-1]["map", "latent"], out_slow[-1]["map", "latent"])
    assert out_fast[-1]["map", "mask"][1].sum() < out_fast[-1]["map", "mask"][0].sum()


def test_step_counter_restarts_at_each_reset():
    env = make_env()
    t = env.transform
    run(env, [NO_GRASP] * (T - 2))
    td = env.reset()  # tau back to 0: the next update is T steps after this reset
    for step in range(1, T + 1):
        td["action"] = NO_GRASP
        td = env.step(td)["next"]
        assert steps_of(t).item() == (K if step == T else 0)


def test_no_update_while_grasping():
    env = make_env()
    t = env.transform
    run(env, [GRASP] * T)
    assert steps_of(t).item() == 0 and t.num_updates == 0
    assert torch.equal(t.grid.table, torch.zeros_like(t.grid.table))
    env.reset()
    env.transform.pause_while_grasped = False
    run(env, [GRASP] * T)
    assert steps_of(t).item() == K


@pytest.mark.parametrize("exclude", ["robot", None])
def test_robot_pixels_never_enter_the_map(exclude):
    env = make_env(exclude_ids=exclude)
    out = run(env, [NO_GRASP] * T)[-1]
    coords, mask = out["map", "coords"], out["map", "mask"]
    # The robot block sits 0.5 m above the floor; the box top at 0.2 m.
    top = coords[mask][:, 2].max().item()
    if exclude == "robot":
        assert top < 0.45
    else:
        assert top > 0.45


@pytest.mark.parametrize("pools", [True, False])
def test_online_targets_never_pool_robot_pixels(pools):
    encoder = SegmentationPatchEncoder(patch=3, pools_pixel_mask=pools)
    base = MockRGBDEnv(obs_mode="rgbd", size=30)
    env = TransformedEnv(
        base,
        LatentMapTransform(CONFIG, make_decoder(), encoder, cameras=[CAM], exclude_ids="robot"),
    )
    frames = env.reset().unsqueeze(0)
    points, targets, valid = env.transform._dataset(frames, torch.tensor([0]))
    seg = frames["sensor_data", CAM, "segmentation"][0, ..., 0]
    patches = seg.unfold(0, 3, 3).unfold(1, 3, 3).reshape(-1, 9)
    straddling = (patches == ROBOT).any(-1) & (patches != ROBOT).any(-1)
    assert straddling.any()
    # A patch that shows some robot is kept (when its depth allows) only when its target can be
    # pooled over the other pixels; every kept target then lies in the span of floor and box.
    assert valid[0, straddling].any() == pools
    basis = torch.linalg.qr(encoder.table[[FLOOR, BOX]].T).Q
    kept = targets[valid]
    assert (kept - kept @ basis @ basis.T).norm(dim=-1).max() < 1e-5


@pytest.mark.parametrize("clear", [True, False])
def test_clear_free_space_forgets_a_moved_object(clear):
    env = make_env(clear_free_space=clear)
    td = run(env, [NO_GRASP] * T)[-1]
    top = td["map", "coords"][td["map", "mask"]][:, 2].max().item()
    assert top > 0.15  # the box top (0.2 m) is mapped
    env.base_env.box_offset = 3.0  # the box is taken away
    for _ in range(T):
        td = env.step(td.set("action", NO_GRASP))["next"]
    top = td["map", "coords"][td["map", "mask"]][:, 2].max().item()
    if clear:
        assert top < 0.15  # the frame sees the floor through where the box was
    else:
        assert top > 0.15  # Algorithm 1 alone never forgets the box


def test_offline_mode_uses_the_prior_as_is_and_never_renders():
    online = make_env()
    run(online, [NO_GRASP] * T)
    prior = online.transform.grid.export_sparse(0)
    env = TransformedEnv(
        MockRGBDEnv(obs_mode="state"),
        LatentMapTransform(
            CONFIG, make_decoder(), None, cameras=[CAM], mode="offline", priors=prior
        ),
    )
    out = run(env, [NO_GRASP] * (2 * T))
    assert env.base_env.render_calls == 0
    fitted = online.transform._latent[0]
    mask = online.transform.grid.observed_mask(-1)[0]
    torch.testing.assert_close(out[-1]["map", "latent"][mask], fitted[mask])
    assert torch.equal(out[0]["map", "mask"], out[-1]["map", "mask"])
    assert torch.equal(out[-1]["map", "mask"], mask & env.transform.grid.vertex_in_bounds(-1))


def test_reset_starts_each_env_from_its_scene_prior_with_fresh_optimiser():
    # Two priors: fitted maps of scene 0 (camera still) and scene 1 (a different view).
    a, b = make_env(), make_env()
    run(a, [NO_GRASP] * T)
    b.base_env.t += 20  # another part of the floor
    b.transform._reset(TensorDict({}, []), b.base_env.reset())
    td = TensorDict({"action": NO_GRASP}, [])
    for _ in range(T):
        td = b.step(td.set("action", NO_GRASP))["next"]
    priors = {0: a.transform.grid.export_sparse(0), 1: b.transform.grid.export_sparse(0)}
    env = make_env(batch_size=(2,), priors=priors)
    env.base_env.episodes[:] = torch.tensor([0, 1])  # env 0 starts in scene 0, env 1 in scene 1
    td = env.reset()
    assert td["extra", "scene_id"].tolist() == [0, 1]
    t = env.transform
    for i, scene in enumerate([0, 1]):
        expected = HashGridMap.from_config(CONFIG, init_scale=0.0)
        expected.reset_maps(values=priors[scene])
        assert torch.equal(t.grid.table[i], expected.table[0])
    assert steps_of(t).tolist() == [0, 0]
    run(env, [NO_GRASP] * T)  # (run() resets first: scenes now 0 and 1 again after the cycle)
    assert steps_of(t).tolist() == [K, K]
    td = env.reset()
    assert steps_of(t).tolist() == [0, 0]  # optimiser state restarts with the map


def test_missing_scene_prior_fails_clearly():
    env = make_env(priors={5: HashGridMap.from_config(CONFIG).export_sparse(0)})
    with pytest.raises(KeyError, match="no offline map prior for scene id 0"):
        env.reset()


def test_priors_of_another_grid_decoder_or_encoder_fail_clearly():
    other = GridConfig((-0.5, -0.5, -0.1), (1.0, 0.5, 0.7), (0.2, 0.05), 4, False, None)
    env = make_env(priors=HashGridMap.from_config(other).export_sparse(0))
    with pytest.raises(ValueError, match="resolutions"):
        env.reset()
    sparse = HashGridMap.from_config(CONFIG).export_sparse(0)
    fitted_elsewhere = type(sparse)(**{**sparse.__dict__, "decoder_fingerprint": "0123abcd"})
    with pytest.raises(ValueError, match="decoder_fingerprint"):
        make_env(priors=fitted_elsewhere).reset()
    wrong_encoder = type(sparse)(**{**sparse.__dict__, "encoder_name": "dinov2"})
    with pytest.raises(ValueError, match="encoder_name.*dinov2.*mock-segmentation"):
        make_env(priors=wrong_encoder).reset()


def test_partial_reset_leaves_other_envs_untouched():
    env = make_env(batch_size=(2,))
    t = env.transform
    last = run(env, [NO_GRASP] * T)[-1]
    table, state = t.grid.table.detach().clone(), copy.deepcopy(t._optim.state[t.grid.table])
    td = env.reset(last.set("_reset", torch.tensor([[True], [False]])))
    assert torch.equal(t.grid.table[1], table[1])
    for name in ("step", "exp_avg", "exp_avg_sq"):
        assert torch.equal(t._optim.state[t.grid.table][name][1], state[name][1])
    assert not t.grid.table[0].any() and not t._optim.state[t.grid.table]["step"][0].any()
    assert not td["map", "mask"][0].any() and td["map", "mask"][1].any()


def test_batched_maps_equal_per_env_maps():
    actions = [torch.stack([NO_GRASP, GRASP if s == T - 1 else NO_GRASP]) for s in range(2 * T)]
    batched = make_env(batch_size=(2,))
    run(batched, actions)
    assert steps_of(batched.transform).tolist() == [2 * K, K]  # env 1 grasped at the first update
    for i in range(2):
        single = make_env()
        run(single, [a[i] for a in actions])
        torch.testing.assert_close(batched.transform.grid.table[i], single.transform.grid.table[0])


def test_state_mode_renders_and_encodes_only_on_update_steps():
    env = make_env("state")
    run(env, [NO_GRASP] * (3 * T + 2))
    assert env.base_env.render_calls == 3
    assert env.transform.encoder.calls == 3


def test_state_mode_asks_ahead_for_each_update_steps_capture():
    env = make_env("state")
    # Grasping from step 2T + 1 on until 3T: step 3T updates nothing, and was not asked for.
    actions = [NO_GRASP] * (2 * T) + [GRASP] * T + [NO_GRASP] * (T + 1)
    run(env, actions)
    assert env.base_env.capture_requests == [[T - 1], [2 * T - 1], [4 * T - 1]]
    assert env.base_env.render_calls == 3 and env.transform.num_updates == 3
    for other in (make_env("rgbd"), make_env("state", mode="offline")):
        run(other, [NO_GRASP] * (2 * T))
        assert other.base_env.capture_requests == []  # frames in the observation, or no updates


def make_serial_env(obs_mode, **kwargs):
    """A transform over a SerialEnv of two mock envs: frames rendered at the update step."""
    return TransformedEnv(
        SerialEnv(2, lambda: MockRGBDEnv(obs_mode=obs_mode)), make_transform(**kwargs)
    )


@pytest.mark.parametrize("obs_mode", ["rgbd", "rgbd reused", "state", "serial state"])
@pytest.mark.parametrize("delay", [2, T])
def test_a_delayed_update_is_the_same_update_fitted_later(obs_mode, delay):
    build = make_serial_env if obs_mode.startswith("serial") else make_env
    mode = "state" if obs_mode.endswith("state") else "rgbd"
    exact, delayed = build(mode), build(mode, update_delay=delay)
    if obs_mode == "rgbd reused":  # each step's frames overwrite the last ones' tensors
        exact.base_env.reuse_frame_buffers = delayed.base_env.reuse_frame_buffers = True
    steps = 4 * T
    now, late = run(exact, [NO_GRASP] * steps), run(delayed, [NO_GRASP] * steps)
    # Step s + delay of the delayed map shows what step s of the exact one showed: the same
    # frames (the camera moves every step) built the same updates, in the same order.
    for s in range(delay, steps):
        for key in (("map", "latent"), ("map", "mask")):
            assert torch.equal(late[s][key], now[s - delay][key]), (s, key)
    assert late[delay - 1]["map", "mask"].sum() == 0 < late[T + delay - 1]["map", "mask"].sum()
    assert delayed.transform.num_updates == exact.transform.num_updates - 1  # one still pending
    if obs_mode == "state":  # one capture per update, each asked for ahead
        assert delayed.base_env.render_calls == exact.base_env.render_calls == 4
        assert delayed.base_env.capture_requests == exact.base_env.capture_requests


def test_a_reset_drops_the_pending_update_of_that_env_only():
    # Frames from the observation: a batched env's capture would be dropped for all its envs.
    env = make_env("rgbd", batch_size=(2,), update_delay=T)
    td = run(env, [NO_GRASP.expand(2, 2)] * T)[-1]  # both updates of step T pending
    td["_reset"] = torch.tensor([[True], [False]])
    td = env.reset(td)
    out = run(env, [NO_GRASP] * T, td)
    assert steps_of(env.transform).tolist() == [0, K]  # env 1's update landed at step 2T
    assert not out[-1]["map", "mask"][0].any() and out[-1]["map", "mask"][1].any()


def test_state_dict_round_trip_and_continuation():
    a = make_env()
    run(a, [NO_GRASP] * (T + 2))
    sd = a.transform.state_dict()
    b = make_env()
    b.reset()
    b.transform.load_state_dict(sd)
    b.transform.tau.copy_(a.transform.tau)
    b.base_env.t.copy_(a.base_env.t)
    assert torch.equal(b.transform.grid.table, a.transform.grid.table)
    for name in ("step", "exp_avg", "exp_avg_sq"):
        assert torch.equal(
            b.transform._optim.state[b.transform.grid.table][name],
            a.transform._optim.state[a.transform.grid.table][name],
        )
    for env in (a, b):
        td = TensorDict({"action": NO_GRASP}, [])
        for _ in range(T):
            td = env.step(td.set("action", NO_GRASP))["next"]
    assert torch.equal(b.transform.grid.table, a.transform.grid.table)
    fresh = make_transform()
    with pytest.raises(RuntimeError):
        fresh.load_state_dict(sd)


def test_load_state_dict_drops_updates_still_pending():
    env = make_env("state", update_delay=T)
    td = run(env, [NO_GRASP] * T)[-1]  # step T's update pending
    saved = env.transform.state_dict()
    env.transform.load_state_dict(saved)  # the loaded maps are not the pending frame's to fit
    run(env, [NO_GRASP] * T, td)
    assert steps_of(env.transform).tolist() == [0]  # step 2T's update is pending in turn


def policy(td):
    return td.set("action", NO_GRASP.expand(*td.batch_size, 2).clone())


def test_same_seed_same_maps_serial_and_parallel():
    serial = SerialEnv(2, make_state_env)
    parallel = ParallelEnv(2, make_state_env, mp_start_method="fork")
    try:
        results = []
        for env in (serial, parallel):
            env.set_seed(0)
            results.append(env.rollout(2 * T, policy)["next", "map", "latent"])
        torch.testing.assert_close(results[0], results[1], rtol=0, atol=0)
        assert results[0][:, -1].abs().sum() > 0
    finally:
        serial.close()
        parallel.close()


def test_multiprocess_collector_workers_hold_their_maps():
    collector = MultiSyncCollector(
        [make_state_env] * 2, policy, frames_per_batch=4 * T, total_frames=8 * T
    )
    try:
        batches = list(collector)
    finally:
        collector.shutdown()
    last = batches[-1]
    assert last["next", "map", "latent"].shape[-1] == 8
    assert last["next", "map", "mask"].any()


@pytest.mark.parametrize("bad", [0.0, float("nan"), float("inf")])
def test_bad_depth_gives_no_update_and_no_crash(bad):
    env = TransformedEnv(MockRGBDEnv(float_depth=True), make_transform())
    env.base_env.depth_override = torch.tensor(bad)
    out = run(env, [NO_GRASP] * T)
    assert steps_of(env.transform).item() == 0
    assert not out[-1]["map", "mask"].any()
    assert torch.isfinite(out[-1]["map", "latent"]).all()


def test_only_the_env_with_valid_points_updates():
    env = TransformedEnv(MockRGBDEnv(batch_size=(2,), float_depth=True), make_transform())
    depth = torch.ones(2, 16, 16)
    depth[1] = 0.0  # env 1 sees nothing
    env.base_env.depth_override = depth
    run(env, [NO_GRASP] * T)
    assert steps_of(env.transform).tolist() == [K, 0]


def test_missing_camera_keys_and_wrong_shapes_fail_clearly():
    class NoCameraEnv(MockRGBDEnv):
        render_cameras = request_camera_capture = None

    env = TransformedEnv(NoCameraEnv(obs_mode="state"), make_transform())
    with pytest.raises(KeyError, match="sensor_data"):
        run(env, [NO_GRASP] * T)

    class BadIntrinsics(MockRGBDEnv):
        def _camera_data(self):
            data = super()._camera_data()
            data["sensor_param"][CAM]["intrinsic_cv"] = torch.zeros(3, 4)
            return data

        def _camera_spec(self):
            spec = super()._camera_spec()
            spec["sensor_param", CAM, "intrinsic_cv"] = spec[
                "sensor_param", CAM, "extrinsic_cv"
            ].clone()
            return spec

    env = TransformedEnv(BadIntrinsics(), make_transform())
    with pytest.raises(ValueError, match=r"intrinsic_cv.*expected \[\*batch, 3, 3\]"):
        run(env, [NO_GRASP] * T)


def test_bad_arguments_fail_clearly():
    with pytest.raises(ValueError, match="needs a patch encoder"):
        LatentMapTransform(CONFIG, make_decoder(), None, cameras=[CAM])
    with pytest.raises(ValueError, match="mode"):
        make_transform(mode="sometimes")
    for delay in (-1, T + 1):
        with pytest.raises(ValueError, match=r"update_delay must be in \[0, update_every=5\]"):
            make_transform(update_delay=delay)
    with pytest.raises(TypeError, match="GridConfig"):
        LatentMapTransform({"bounds": 1}, make_decoder(), SegmentationPatchEncoder())
    env = TransformedEnv(
        MockRGBDEnv(batch_size=(2,)),
        LatentMapTransform(
            HashGridMap.from_config(CONFIG, num_maps=3),
            make_decoder(),
            SegmentationPatchEncoder(),
            cameras=[CAM],
        ),
    )
    with pytest.raises(ValueError, match="holds 3 maps but the env batch has 2"):
        env.reset()
