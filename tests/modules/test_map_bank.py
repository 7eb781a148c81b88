"""MapBankToken: a bank of per-scene offline maps -> each sample's map token by scene id."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from sbp_rl.modules.latent_map.hash_grid import HashGridMap
from sbp_rl.modules.points.attention_pool import AttentionPool
from sbp_rl.modules.points.pointnet import PointNetAggregator
from sbp_rl.modules.policy.map_bank import MapBankToken
from sbp_rl.modules.policy.map_token import MapTokenEncoder


def make_bank_and_grid():
    torch.manual_seed(0)
    grid = HashGridMap((0, 0, 0), (1, 1, 1), (0.5, 0.25), 2, num_maps=3, init_scale=0.5)
    for i, n in enumerate((3, 9, 5)):  # different vertex counts per scene
        grid.mark_observed(torch.rand(n, 3), map_ids=i)
    enc = MapTokenEncoder(
        torch.nn.Linear(4, 8), PointNetAggregator(8, out_dim=16), AttentionPool(16, out_dim=6)
    )
    maps = {2: grid.export_sparse(0), 0: grid.export_sparse(1), 7: grid.export_sparse(2)}
    return MapBankToken(enc).load(maps, grid.config), grid, {2: 0, 0: 1, 7: 2}


def test_bank_holds_each_scenes_observed_finest_vertices():
    bank, grid, slot = make_bank_and_grid()
    features, valid = grid.vertex_features(-1)
    latent, coords, mask = bank.lookup(torch.tensor([2, 0, 7]))
    assert latent.shape[1] == int(valid.sum(-1).max())  # padded to the largest scene
    for row, scene in enumerate((2, 0, 7)):
        n = int(valid[slot[scene]].sum())
        assert int(mask[row].sum()) == n and not mask[row, n:].any()
        torch.testing.assert_close(latent[row, :n], features[slot[scene], valid[slot[scene]]])
        torch.testing.assert_close(coords[row, :n], grid.vertex_coords()[valid[slot[scene]]])
    assert not any(k in bank.state_dict() for k in ("latent", "coords", "mask", "rows"))


def test_tokens_equal_per_sample_encoding_and_cache_in_rollouts():
    bank, _, _ = make_bank_and_grid()
    scenes = torch.tensor([[7, 2], [7, 0]])
    tokens = bank(TensorDict({"extra": {"scene_id": scenes}}, [2, 2]))["map_token"]
    assert tokens.shape == (2, 2, 6)
    reference = bank.encoder(*bank.lookup(scenes.reshape(-1))).reshape(2, 2, 6)
    torch.testing.assert_close(tokens, reference)
    assert not bank._tokens  # training mode: nothing cached
    bank.eval()
    with torch.no_grad():
        for _ in range(2):
            cached = bank(TensorDict({"extra": {"scene_id": scenes}}, [2, 2]))["map_token"]
            torch.testing.assert_close(cached, tokens)
    assert sorted(i for _, i in bank._tokens) == [0, 2, 7]
    bank.train()
    assert not bank._tokens


def test_errors():
    bank, grid, _ = make_bank_and_grid()
    with pytest.raises(
        KeyError, match=r"no map for scene ids \[1, 500\] \(the bank holds \[0, 2, 7\]"
    ):
        bank.lookup(torch.tensor([0, 1, 500]))
    with pytest.raises(ValueError, match="maps is empty"):
        bank.load({}, grid.config)
    with pytest.raises(ValueError, match="scene ids must be >= 0"):
        bank.load({-1: grid.export_sparse(0)}, grid.config)


def test_without_a_scene_id_only_a_one_map_bank_answers():
    bank, grid, _ = make_bank_and_grid()  # three scenes: which map is unknown
    with pytest.raises(KeyError, match="no .*scene_id.* entry"):
        bank(TensorDict({}, [2]))
    bank.load({4: grid.export_sparse(0)}, grid.config)  # a task without scenes: one map
    bank.eval()
    alone = bank(TensorDict({}, [2]))["map_token"]
    tagged = bank(TensorDict({"extra": {"scene_id": torch.tensor([4, 4])}}, [2]))["map_token"]
    torch.testing.assert_close(alone, tagged)


def test_cached_tokens_follow_weights_written_in_place():
    """Collection runs without gradients in train mode: tokens are cached per scene, and a weight
    update written in place (a collector's shared-memory sync) is seen, so cached and uncached
    tokens always agree."""
    bank, _, _ = make_bank_and_grid()
    td = TensorDict({"extra": {"scene_id": torch.tensor([7, 2, 7])}}, [3])
    with torch.no_grad():
        first = bank(td.clone())["map_token"]
        assert sorted(i for _, i in bank._tokens) == [2, 7]
        for p in bank.encoder.parameters():
            if p.requires_grad:
                p.add_(0.1)  # in place: no new tensor, no train()/eval() call
        cached = bank(td.clone())["map_token"]
    uncached = bank(td.clone())["map_token"]  # with gradients: never from the cache
    torch.testing.assert_close(cached, uncached.detach())
    assert not torch.allclose(cached, first)


def test_named_banks_and_samples_that_carry_their_own_map():
    bank, grid, _ = make_bank_and_grid()
    bank.load({0: grid.export_sparse(2)}, grid.config, name="ood")
    assert bank.names == ["default", "ood"] and bank.active == "ood"
    scene0 = TensorDict({"extra": {"scene_id": torch.tensor([0])}}, [1])
    ood = bank(scene0.clone())["map_token"]
    default = bank.use("default")(scene0.clone())["map_token"]
    latent, coords, mask = bank.use("ood").lookup(torch.tensor([0]))
    own = TensorDict({"map": {"latent": latent, "coords": coords, "mask": mask}}, [1])
    torch.testing.assert_close(bank(own)["map_token"], ood)  # its own map, not the bank's
    assert not torch.allclose(ood, default)
    with pytest.raises(KeyError, match="no bank named 'val'"):
        bank.use("val")
    empty = MapBankToken(bank.encoder)
    with pytest.raises(KeyError, match="no maps loaded"):
        empty(scene0.clone())
