"""The shared evaluation loop: episodes per seed, the per-episode hook, the RNG left untouched."""

import torch

from sbp_rl.train.evaluation import evaluate, random_policy
from tests.mocks import MockRGBDEnv


def test_evaluate_counts_episodes_calls_the_hook_and_restores_the_rng():
    env = MockRGBDEnv(obs_mode="state")
    resets, steps = [], []

    def act(td):
        steps.append(1)
        return td.set("action", torch.zeros(2))

    before = torch.random.get_rng_state()
    stats = evaluate(
        act, env, seeds=[0, 1], episodes_per_seed=2, max_steps=3, on_reset=lambda: resets.append(1)
    )
    assert torch.equal(
        torch.random.get_rng_state(), before
    )  # evaluating never moves training's RNG
    assert stats["episodes"] == 4 and len(resets) == 4 and len(steps) == 4 * 3
    assert stats["episode_length"] == 3 and stats["success_once"] == 0.0
    random = evaluate(random_policy(env), env, seeds=[0], episodes_per_seed=1, max_steps=2)
    assert random["episodes"] == 1
