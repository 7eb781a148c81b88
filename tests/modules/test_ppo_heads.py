import pytest
import torch
from _mock_env import MockMapEnv
from tensordict import TensorDict
from tensordict.nn import TensorDictSequential
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from sbp_rl.modules.encoders.image import SmallCNN, make_image_encoder_module
from sbp_rl.modules.points.attention_pool import AttentionPool
from sbp_rl.modules.points.point_transformer import PointTransformerAggregator
from sbp_rl.modules.points.pointnet import PointNetAggregator
from sbp_rl.modules.policy.fusion import GatedMapFusion
from sbp_rl.modules.policy.map_token import MapTokenEncoder, make_map_token_module
from sbp_rl.modules.policy.ppo_heads import make_ppo_actor, make_ppo_actor_critic, make_ppo_critic
from sbp_rl.modules.policy.task_embedding import TaskEmbedding, make_task_embedding_module


def test_actor_respects_spec_bounds_and_returns_log_prob():
    spec = Bounded(torch.tensor([0.0, -2.0]), torch.tensor([1.0, 2.0]), (2,))
    actor = make_ppo_actor(6, spec, hidden_dim=8)
    td = actor(TensorDict({"embedding": 10 * torch.randn(64, 6)}, [64]))
    assert td["action"].shape == (64, 2) and td["action_log_prob"].shape == (64,)
    assert td["loc"].shape == td["scale"].shape == (64, 2) and (td["scale"] > 0).all()
    assert (td["action"] >= spec.space.low).all() and (td["action"] <= spec.space.high).all()
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        det = actor(td.select("embedding").clone())["action"]
    assert torch.isfinite(det).all()


def test_normal_actor_and_critic():
    actor = make_ppo_actor(6, Unbounded((3,)), hidden_dim=8, distribution="normal")
    td = actor(TensorDict({"embedding": torch.randn(5, 6)}, [5]))
    assert td["action"].shape == (5, 3) and td["action_log_prob"].shape == (5,)
    critic = make_ppo_critic(6, hidden_dim=8, num_layers=1)
    assert critic(td)["state_value"].shape == (5, 1)


def test_actor_spec_errors():
    with pytest.raises(ValueError, match="bounded"):
        make_ppo_actor(6, Unbounded((3,)))
    with pytest.raises(ValueError, match="action_spec_unbatched"):
        make_ppo_actor(6, Bounded(-1.0, 1.0, (4, 3)))
    with pytest.raises(ValueError, match="single action"):
        make_ppo_actor(6, Composite(a=Bounded(-1.0, 1.0, (3,)), b=Bounded(-1.0, 1.0, (3,))))
    with pytest.raises(ValueError, match="distribution"):
        make_ppo_actor(6, Bounded(-1.0, 1.0, (3,)), distribution="beta")
    actor = make_ppo_actor(6, Composite(action=Bounded(-1.0, 1.0, (3,))), hidden_dim=8)
    assert actor(TensorDict({"embedding": torch.randn(2, 6)}, [2]))["action"].shape == (2, 3)


def _build(env, *, zero_token=False, seed=0, aggregator="pointnet"):
    """Map token -> image encoder -> task embedding -> fusion -> actor/critic, from the specs."""
    torch.manual_seed(seed)
    obs = env.observation_spec
    latent_dim = obs["map", "latent"].shape[-1]
    proprio_dim = obs["proprio"].shape[-1]
    num_tasks = obs["extra", "task_id"].space.n
    decoder = nn.Sequential(nn.Linear(latent_dim, 8), nn.ReLU(), nn.Linear(8, 8))
    if aggregator == "pointnet":
        agg = PointNetAggregator(8, 16, (16,))
    else:
        agg = PointTransformerAggregator(8, dims=(8, 16), num_samples=(10, 4), num_neighbors=4)
    map_encoder = MapTokenEncoder(decoder, agg, AttentionPool(16, 2, out_dim=8))
    image = make_image_encoder_module(SmallCNN(12, channels=(4, 8)), env.camera)
    task = make_task_embedding_module(TaskEmbedding(num_tasks, 4))
    fusion = GatedMapFusion(8, [12, proprio_dim, 4], zero_token=zero_token)
    modules = [image, task, fusion]
    if not zero_token:
        modules.insert(0, make_map_token_module(map_encoder))
    avo = make_ppo_actor_critic(
        TensorDictSequential(*modules), fusion.out_dim, env.action_spec_unbatched, hidden_dim=16
    )
    return avo, map_encoder, fusion


def _collect_and_loss(seed=0, zero_token=False, aggregator="pointnet"):
    env = MockMapEnv(num_envs=2, max_steps=4)
    env.set_seed(seed)
    avo, map_encoder, fusion = _build(env, zero_token=zero_token, seed=seed, aggregator=aggregator)
    policy, value = avo.get_policy_operator(), avo.get_value_operator()
    collector = Collector(
        env, policy, frames_per_batch=12, total_frames=12, auto_register_policy_transforms=False
    )
    try:
        batch = next(iter(collector))
    finally:
        collector.shutdown()
    GAE(gamma=0.99, lmbda=0.95, value_network=value)(batch)
    loss_module = ClipPPOLoss(policy, value)
    losses = loss_module(batch)
    total = losses["loss_objective"] + losses["loss_critic"] + losses["loss_entropy"]
    total.backward()
    return batch, losses, avo, map_encoder, fusion


@pytest.mark.parametrize("aggregator", ["pointnet", "point_transformer"])
def test_policy_runs_in_collector_and_ppo_gradients_are_finite(aggregator):
    """Collector rollout, GAE (which vmaps the value network) and ClipPPOLoss on one batch."""
    batch, losses, avo, map_encoder, fusion = _collect_and_loss(aggregator=aggregator)
    assert batch.batch_size == (2, 6)
    assert batch["map_token"].shape == (2, 6, 8) and batch["embedding"].shape == (2, 6, 29)
    assert batch["next", "done"].any()  # episodes of 4 steps: resets happened inside
    assert all(torch.isfinite(v).all() for v in losses.values())
    trained = [
        fusion.gate_logit,
        *map_encoder.aggregator.parameters(),
        *map_encoder.pool.parameters(),
    ]
    trained += list(avo.get_policy_head().parameters()) + list(avo.get_value_head().parameters())
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in trained)
    assert all(p.grad is None for p in map_encoder.decoder.parameters())
    encoder_params = [p for n, p in avo.module[0].named_parameters() if "decoder" not in n]
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in encoder_params)


def test_a_loss_on_the_value_head_runs_the_encoder_once_with_the_same_gradients():
    """``ClipPPOLoss(policy, value_head)``: the critic reads the actor's embedding."""
    batch, _, avo, map_encoder, _ = _collect_and_loss()
    calls = []
    map_encoder.register_forward_hook(lambda *_: calls.append(1))
    results = []
    for critic in (avo.get_value_operator(), avo.get_value_head()):
        avo.zero_grad()
        calls.clear()
        torch.manual_seed(0)  # the same samples of the entropy estimate
        losses = ClipPPOLoss(avo.get_policy_operator(), critic)(batch)
        (losses["loss_objective"] + losses["loss_critic"] + losses["loss_entropy"]).backward()
        grads = [p.grad.clone() for p in avo.parameters() if p.grad is not None]
        results.append((len(calls), losses, grads))
    (twice, losses2, grads2), (once, losses1, grads1) = results
    assert (twice, once) == (2, 1)
    for key in ("loss_objective", "loss_critic", "loss_entropy"):
        torch.testing.assert_close(losses1[key], losses2[key])
    assert len(grads1) == len(grads2)
    for a, b in zip(grads1, grads2, strict=True):
        torch.testing.assert_close(a, b)


def test_ppo_batch_is_deterministic_under_a_seed():
    batch1, losses1, *_ = _collect_and_loss(seed=3)
    batch2, losses2, *_ = _collect_and_loss(seed=3)
    torch.testing.assert_close(batch1["action"], batch2["action"])
    for key in ("loss_objective", "loss_critic", "loss_entropy"):
        torch.testing.assert_close(losses1[key], losses2[key])
    batch3, *_ = _collect_and_loss(seed=4)
    assert not torch.allclose(batch1["action"], batch3["action"])


def test_stage1_policy_ignores_the_map_in_a_collector():
    batch, losses, avo, map_encoder, _ = _collect_and_loss(zero_token=True)
    assert "map_token" not in batch.keys()
    assert all(p.grad is None for p in map_encoder.parameters())
    assert torch.isfinite(losses["loss_objective"])
    policy = avo.get_policy_operator()
    td = batch[:, 0].exclude("action", "action_log_prob", "loc", "scale", "next")
    other = td.clone()
    other["map", "latent"] = torch.randn_like(other["map", "latent"]) * 100
    other["map", "mask"] = ~other["map", "mask"]
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        torch.testing.assert_close(policy(other)["loc"], policy(td)["loc"])
