"""LatticeReadout and the map token's semantic heads reading the map between its vertices."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from sbp_rl.modules.latent_map.hash_grid import HashGridMap
from sbp_rl.modules.latent_map.lattice_readout import LatticeReadout, table_slab_points
from sbp_rl.modules.points.attention_pool import AttentionPool
from sbp_rl.modules.points.pointnet import PointNetAggregator
from sbp_rl.modules.policy.map_bank import MapBankToken
from sbp_rl.modules.policy.map_token import MapTokenEncoder


class Decoder(torch.nn.Linear):
    def __init__(self, d: int, k: int) -> None:
        super().__init__(d, k)
        self.out_dim = k


def observed_grid(num_maps: int = 1, bounds_max=(0.7, 0.8, 0.2)) -> HashGridMap:
    torch.manual_seed(0)
    grid = HashGridMap((0, 0, 0), bounds_max, (0.2, 0.1), 3, num_maps=num_maps, init_scale=1.0)
    hi = torch.tensor(bounds_max)
    for i in range(num_maps):
        grid.mark_observed(torch.rand(4000, 3) * hi, map_ids=i)
    return grid


def test_readout_is_the_maps_latent_between_vertices():
    """Coarse resolution a multiple of the finest: interpolating the vertices reproduces the map."""
    grid = observed_grid(num_maps=2)
    latent, mask = grid.vertex_features(-1)
    coords = grid.vertex_coords(-1).expand(2, -1, -1)
    points = torch.rand(50, 3) * torch.tensor([0.7, 0.8, 0.2])
    at, valid = LatticeReadout(grid.config, points)(latent, coords, mask)
    assert at.shape == (2, 50, 6) and valid.all()
    expected, _ = grid(points.expand(2, -1, -1))
    torch.testing.assert_close(at, expected, atol=1e-5, rtol=1e-5)
    # only some vertices given (a bank's observed ones, padded): the same latents where observed
    keep = mask.clone()
    keep[:, ::3] = False
    at2, valid2 = LatticeReadout(grid.config, points)(latent, coords, keep)
    assert not torch.allclose(at2, at)  # the dropped vertices count as zeros
    order = torch.randperm(coords.shape[1])
    at3, valid3 = LatticeReadout(grid.config, points)(
        latent[:, order], coords[:, order], keep[:, order]
    )
    torch.testing.assert_close(at3, at2)
    assert torch.equal(valid3, valid2)


def test_points_outside_the_bounds_and_bad_slabs_are_refused():
    grid = observed_grid()
    with pytest.raises(ValueError, match="inside the grid's bounds"):
        LatticeReadout(grid.config, torch.tensor([[0.1, 0.1, 0.5]]))
    with pytest.raises(ValueError, match="outside the grid's z bounds"):
        table_slab_points(grid.config, 0.05, [0.3])
    points = table_slab_points(grid.config, 0.1, [0.05, 0.1])
    assert points.shape == (2 * 8 * 9, 3)
    assert torch.equal(points[:, 2].unique(), torch.tensor([0.05, 0.1]))


def make_encoder(grid: HashGridMap, lattice: bool) -> MapTokenEncoder:
    readout = LatticeReadout(grid.config, table_slab_points(grid.config, 0.05, [0.05]))
    return MapTokenEncoder(
        Decoder(6, 8),
        PointNetAggregator(8, out_dim=16),
        AttentionPool(16, out_dim=4),
        centroids=2,
        learn_queries=False,
        lattice=readout if lattice else None,
    )


def test_bank_centroids_on_a_lattice_equal_the_samples_own_maps_and_are_standardised():
    grid = observed_grid(num_maps=3)
    enc = make_encoder(grid, lattice=True)
    bank = MapBankToken(enc).load({i: grid.export_sparse(i) for i in range(3)}, grid.config)
    raw = bank.raw_centroids()
    assert raw.shape == (3, 6)
    enc.fit_centroid_norm(raw)
    scenes = torch.tensor([2, 0, 2, 1])
    tokens = bank(TensorDict({"extra": {"scene_id": scenes}}, [4]))["map_token"]
    own = enc(*bank.lookup(scenes))  # a sample's own map (online mapping's path)
    torch.testing.assert_close(tokens, own)
    centroids = bank(TensorDict({"extra": {"scene_id": torch.arange(3)}}, [3]))["map_token"][:, 4:]
    torch.testing.assert_close(centroids.mean(0), torch.zeros(6), atol=1e-5, rtol=0)
    xy = [0, 1, 3, 4]  # one height: z is constant (its scale floored)
    torch.testing.assert_close(centroids.std(0)[xy], torch.ones(4), atol=1e-4, rtol=0)
    # new queries: the cached centroids follow
    with torch.no_grad():
        enc.semantic_query.mul_(-1)
    moved = bank(TensorDict({"extra": {"scene_id": scenes}}, [4]))["map_token"]
    # the bank's batched readout and the per-sample one sum in another order: values near 0
    # (standardised centroids are O(1)) differ by ~1e-5
    torch.testing.assert_close(moved, enc(*bank.lookup(scenes)), atol=1e-4, rtol=1e-5)
    assert not torch.allclose(moved[:, 4:], tokens[:, 4:])
    with pytest.raises(ValueError, match="pass centroids="):
        enc.encode_features(*bank._bank().lookup(scenes, decoded=True))


def test_vertex_centroids_without_a_lattice_are_unchanged_by_the_bank():
    grid = observed_grid(num_maps=2)
    enc = make_encoder(grid, lattice=False)
    bank = MapBankToken(enc).load({i: grid.export_sparse(i) for i in range(2)}, grid.config)
    scenes = torch.tensor([1, 0])
    tokens = bank(TensorDict({"extra": {"scene_id": scenes}}, [2]))["map_token"]
    torch.testing.assert_close(tokens, enc(*bank.lookup(scenes)))


def test_centroids_seen_from_a_pose_are_offsets_cached_or_not_online_or_offline():
    """``centroid_origin``: each head's centroid minus the sample's position, on the standardised
    scale; the scene's token is still cached (only the subtraction is per sample), and a sample
    carrying its own map gets the same offsets."""
    grid = observed_grid(num_maps=3)
    enc = make_encoder(grid, lattice=True)
    enc.coord_scale = 2.0
    enc.coord_center.fill_(0.1)
    maps = {i: grid.export_sparse(i) for i in range(3)}
    bank = MapBankToken(enc, centroid_origin=("extra", "tcp_pose")).load(maps, grid.config)
    enc.fit_centroid_norm(bank.raw_centroids())
    assert bank.in_keys == [("extra", "scene_id"), ("extra", "tcp_pose")]
    scenes = torch.tensor([2, 0, 2, 1])
    pose = torch.rand(4, 7)  # position, then a quaternion the offsets ignore
    td = TensorDict({"extra": {"scene_id": scenes, "tcp_pose": pose}}, [4])
    tokens = bank(td.clone())["map_token"]
    raw = bank.raw_centroids()[scenes]  # rows in scene order here
    origin = ((pose[:, :3] - 0.1) * 2.0).repeat(1, 2)
    # one scale per head: the rms of its three (the lattice's z does not vary: floored at 1e-3)
    scale = enc.centroid_std.reshape(2, 3).square().mean(-1).sqrt().repeat_interleave(3)
    assert enc.centroid_std[2] == 1e-3 and scale[2] > 0.1 * enc.centroid_std[:2].min()
    torch.testing.assert_close(tokens[:, 4:], (raw - origin) / scale)
    plain = MapBankToken(enc).load(maps, grid.config)
    torch.testing.assert_close(tokens[:, :4], plain(td.clone())["map_token"][:, :4])
    with torch.no_grad():  # cached per scene: the same, and the offsets still follow the pose
        cached = bank(td.clone())["map_token"]
        moved = bank(td.clone().set(("extra", "tcp_pose"), pose + 0.05))["map_token"]
    torch.testing.assert_close(cached, tokens)
    torch.testing.assert_close(moved[:, 4:], tokens[:, 4:] - 0.1 / scale)
    latent, coords, mask = bank.lookup(scenes)
    own = td.clone().update({"map": {"latent": latent, "coords": coords, "mask": mask}})
    torch.testing.assert_close(bank(own)["map_token"], tokens)
    with pytest.raises(KeyError, match="centroid_origin .*tcp_pose.* is not in the input"):
        bank(td.clone().exclude(("extra", "tcp_pose")))
    with pytest.raises(ValueError, match="at least 3 values"):
        enc.centroids_relative_to(tokens, pose[:, :2])
    no_heads = MapTokenEncoder(Decoder(6, 8), PointNetAggregator(8, 16), AttentionPool(16))
    with pytest.raises(ValueError, match="semantic heads"):
        MapBankToken(no_heads, centroid_origin=("extra", "tcp_pose"))


def test_the_requested_heads_centroid_comes_first():
    """``centroid_first``: each sample's head (its task id) moves to the first three centroid
    values, the others follow in order; the pooled part is untouched."""
    grid = observed_grid(num_maps=2)
    enc = make_encoder(grid, lattice=True)
    maps = {i: grid.export_sparse(i) for i in range(2)}
    plain = MapBankToken(enc).load(maps, grid.config)
    first = MapBankToken(enc, centroid_first=("extra", "task_id")).load(maps, grid.config)
    td = TensorDict(
        {"extra": {"scene_id": torch.tensor([0, 1, 1]), "task_id": torch.tensor([[1], [0], [1]])}},
        [3],
    )
    base, moved = plain(td.clone())["map_token"], first(td.clone())["map_token"]
    torch.testing.assert_close(moved[:, :4], base[:, :4])
    torch.testing.assert_close(moved[0, 4:], torch.cat([base[0, 7:], base[0, 4:7]]))
    torch.testing.assert_close(moved[1, 4:], base[1, 4:])
    torch.testing.assert_close(moved[2, 4:], torch.cat([base[2, 7:], base[2, 4:7]]))
    with pytest.raises(ValueError, match=r"head indices must be in \[0, 2\)"):
        first(td.clone().set(("extra", "task_id"), torch.tensor([[2], [0], [0]])))


def test_the_token_follower_moves_the_gripper_towards_the_requested_heads_centroid():
    """The scripted reference: its action is the metric offset from the gripper to where the
    requested object's head finds it (standardisation undone), a fraction of it per step."""
    from sbp_rl.modules.policy.token_follower import TokenFollower

    grid = observed_grid(num_maps=3)
    enc = make_encoder(grid, lattice=True)
    enc.coord_scale = 2.0
    enc.coord_center.fill_(0.1)
    maps = {i: grid.export_sparse(i) for i in range(3)}
    bank = MapBankToken(
        enc, centroid_origin=("extra", "tcp_pose"), centroid_first=("extra", "task_id")
    ).load(maps, grid.config)
    enc.fit_centroid_norm(bank.raw_centroids())
    follower = TokenFollower(bank, action_dim=4, gain=0.05, max_step=0.1)
    scenes, task = torch.tensor([2, 0, 2, 1]), torch.tensor([1, 0, 0, 1])
    pose = torch.rand(4, 7) * 0.5
    td = TensorDict({"extra": {"scene_id": scenes, "tcp_pose": pose, "task_id": task}}, [4])
    action = follower(td)["action"]
    raw = bank.raw_centroids()[scenes].unflatten(-1, (2, 3))[torch.arange(4), task]
    goal = raw / 2.0 + 0.1  # the requested head's centroid in metres
    torch.testing.assert_close(action[:, :3], 0.05 * (goal - pose[:, :3]) / 0.1)
    assert (action[:, 3] == 0).all() and action.abs().max() < 1  # not clipped here
    far = TokenFollower(bank, action_dim=4, gain=10.0)  # a long way per step: clipped
    assert far(td.clone())["action"][:, :3].abs().max() == 1.0
    with pytest.raises(ValueError, match="centroid_origin and centroid_first"):
        TokenFollower(MapBankToken(enc), action_dim=4)
