import pytest
import torch
import torch.nn.functional as F

from sbp_rl.mapping import decode_vertices, localize, vertex_similarity
from sbp_rl.modules.latent_map.decoder import LatentDecoder
from sbp_rl.modules.latent_map.hash_grid import HashGridMap

LO, HI, RES = (0.0, 0.0, 0.0), (1.0, 1.0, 0.5), (0.5, 0.25)


def identity_decoder(dim: int) -> LatentDecoder:
    decoder = LatentDecoder(dim, dim, num_layers=1)
    with torch.no_grad():
        decoder.net[0].weight.copy_(torch.eye(dim))
        decoder.net[0].bias.zero_()
    return decoder


def painted_grid(centre, radius=0.3):
    """Latents [background, object] over a 2-level grid: 'object' near ``centre``, fading out."""
    grid = HashGridMap(LO, HI, RES, features_per_level=2, init_scale=0.0)
    with torch.no_grad():
        for lvl in range(grid.num_levels):
            coords = grid.vertex_coords(lvl)
            closeness = (1 - (coords - torch.tensor(centre)).norm(dim=-1) / radius).clamp_min(0)
            grid.level_table(lvl)[0] = torch.stack([torch.full_like(closeness, 0.2), closeness], -1)
    return grid


def test_decode_vertices_reads_the_observed_finest_vertices():
    torch.manual_seed(0)
    grid = HashGridMap(LO, HI, RES, features_per_level=3, num_maps=2)
    decoder = LatentDecoder(6, 5, hidden_dim=4)
    grid.mark_observed(torch.tensor([[0.1, 0.1, 0.1], [0.9, 0.9, 0.4]]), map_ids=1)
    out = decode_vertices(grid, decoder, map_id=1)
    expected_ids = (grid.observed_mask(-1)[1] & grid.vertex_in_bounds(-1)).nonzero().flatten()
    assert torch.equal(out.vertex_ids, expected_ids) and out.vertex_ids.numel() == 16
    torch.testing.assert_close(out.coords, grid.vertex_coords(-1)[expected_ids])
    latents, valid = grid(out.coords, 1)
    assert valid.all()
    torch.testing.assert_close(out.features, decoder(latents).detach())

    everything = decode_vertices(grid, decoder, map_id=1, observed_only=False, chunk=7)
    assert everything.coords.shape[0] == int(grid.vertex_in_bounds(-1).sum())
    assert decode_vertices(grid, decoder, map_id=0).features.shape == (0, 5)
    with pytest.raises(IndexError, match="map_id"):
        decode_vertices(grid, decoder, map_id=2)


def test_vertex_similarity_is_the_cosine_with_each_query():
    grid = painted_grid((0.5, 0.5, 0.25))
    grid.mark_observed(torch.rand(300, 3, generator=torch.Generator().manual_seed(0)) * 0.5)
    decoder = identity_decoder(4)
    queries = torch.tensor([[0.0, 1.0, 0.0, 1.0], [1.0, 0.0, 1.0, 0.0]])
    coords, sim = vertex_similarity(grid, decoder, queries)
    _, features, _ = decode_vertices(grid, decoder)
    expected = F.normalize(queries, dim=-1) @ F.normalize(features, dim=-1).T
    torch.testing.assert_close(sim, expected)
    coords1, sim1 = vertex_similarity(grid, decoder, queries[0])
    assert sim1.shape == (coords.shape[0],) and torch.equal(coords1, coords)
    with pytest.raises(ValueError, match="query_embedding has size 3"):
        vertex_similarity(grid, decoder, torch.ones(3))
    with pytest.raises(ValueError, match=r"\[k\] or \[Q, k\]"):
        vertex_similarity(grid, decoder, torch.ones(1, 1, 4))


def test_localize_finds_the_painted_object():
    centre = torch.tensor([0.75, 0.25, 0.25])  # a finest-level vertex
    grid = painted_grid(centre.tolist())
    g = torch.Generator().manual_seed(0)
    grid.mark_observed(torch.rand(2000, 3, generator=g) * torch.tensor([1.0, 1.0, 0.5]))
    decoder = identity_decoder(4)
    query = torch.tensor([0.0, 1.0, 0.0, 1.0])  # "object" on both levels
    best, score = localize(grid, decoder, query, top_k=1)
    coords, sim = vertex_similarity(grid, decoder, query)
    torch.testing.assert_close(best, centre)
    assert score == sim.max() and float(score) > 0.6
    xyz, score8 = localize(grid, decoder, query, top_k=8)
    assert float((xyz - centre).norm()) < RES[-1] / 2 and score8 == score

    # The weights are s_i - s_(k+1) over the top k.
    top, idx = sim.topk(9)
    w = top[:8] - top[8]
    torch.testing.assert_close(xyz, (w[:, None] * coords[idx[:8]]).sum(0) / w.sum())

    both, scores = localize(
        grid, decoder, torch.stack([query, torch.tensor([1.0, 0, 1, 0])]), top_k=1
    )
    assert both.shape == (2, 3) and scores.shape == (2,)
    torch.testing.assert_close(both[0], centre)


def test_localize_edge_cases():
    grid = painted_grid((0.5, 0.5, 0.25))
    decoder = identity_decoder(4)
    xyz, score = localize(grid, decoder, torch.ones(4))  # nothing observed
    assert torch.isnan(xyz).all() and torch.isnan(score)
    xyz, _ = localize(grid, decoder, torch.ones(4), observed_only=False, top_k=10**6)
    assert torch.isfinite(xyz).all()  # more vertices asked than exist: all of them
    for bad in (0, 1.5, True):
        with pytest.raises(ValueError, match="top_k"):
            localize(grid, decoder, torch.ones(4), top_k=bad)
