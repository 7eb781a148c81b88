"""EpisodeTally / summarize_episodes: SR and ER of the first episode of each sub-env."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from sbp_rl.episode_stats import EPISODE_METRICS, EpisodeTally, summarize_episodes


def nxt(reward, done, success=None):
    td = {"reward": torch.tensor(reward).unsqueeze(-1), "done": torch.tensor(done).unsqueeze(-1)}
    if success is not None:
        td["success"] = torch.tensor(success)
    return TensorDict(td, [len(reward)])


def test_counts_only_the_first_episode_of_each_env():
    tally = EpisodeTally(3)
    assert not tally.update(nxt([1.0, 1.0, 1.0], [False, True, False], [False, True, False]))
    assert not tally.update(nxt([2.0, 9.0, 2.0], [False, False, True], [True, True, False]))
    assert tally.update(nxt([4.0, 9.0, 9.0], [True, True, True], [False, False, True]))
    torch.testing.assert_close(tally.reward, torch.tensor([7.0, 1.0, 3.0]))
    torch.testing.assert_close(tally.length, torch.tensor([3.0, 1.0, 2.0]))
    assert tally.success_once.tolist() == [True, True, False]
    assert tally.success_at_end.tolist() == [False, True, False]


def test_without_success_entry_nothing_succeeds():
    tally = EpisodeTally(2)
    assert tally.update(nxt([0.5, 0.5], [True, True]))
    assert not tally.success_once.any() and not tally.success_at_end.any()


def test_summary_averages_over_rollouts():
    a, b = EpisodeTally(2), EpisodeTally(1)
    a.update(nxt([1.0, 3.0], [True, True], [True, False]))
    b.update(nxt([2.0], [False], [True]))
    stats = summarize_episodes([a, b])
    assert tuple(stats) == EPISODE_METRICS
    assert stats["episodes"] == 3
    assert stats["success_once"] == pytest.approx(2 / 3)
    assert stats["success_at_end"] == pytest.approx(1 / 3)
    assert stats["reward"] == pytest.approx(2.0) and stats["episode_length"] == 1.0
    with pytest.raises(ValueError, match="no rollouts"):
        summarize_episodes([])
    with pytest.raises(ValueError, match="num_envs must be >= 1"):
        EpisodeTally(0)
