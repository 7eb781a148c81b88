import itertools

import pytest
import torch
from torch.testing import assert_close

from sbp_rl.modules.latent_map import trilinear
from sbp_rl.modules.latent_map.decoder import LatentDecoder, cosine_loss
from sbp_rl.modules.latent_map.grid_config import HASH_PRIMES, GridConfig
from sbp_rl.modules.latent_map.hash_grid import HashGridMap
from sbp_rl.modules.latent_map.huge_pages import empty_table
from sbp_rl.modules.latent_map.row_adam import RowSparseAdam
from sbp_rl.modules.latent_map.sparse_map import SparseMap

LO, HI = (-1.0, -1.0, 0.0), (1.0, 1.0, 1.0)


def make_grid(hashed=False, num_maps=3, res=(0.5, 0.3, 0.17), c=4, table_size=64, **kw):
    torch.manual_seed(0)
    grid = HashGridMap(
        LO,
        HI,
        res,
        c,
        num_maps=num_maps,
        hashed=hashed,
        table_size=table_size,
        dtype=torch.float64,
        **kw,
    )
    with torch.no_grad():
        grid.table.normal_()
    return grid


def sample_points(k, n, seed=0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    lo, hi = torch.tensor(LO, dtype=dtype), torch.tensor(HI, dtype=dtype)
    pts = torch.rand(k, n, 3, generator=g, dtype=dtype) * (hi - lo) + lo
    # Exact corners and faces of the box, a few points outside, NaN and inf.
    pts[:, 0] = lo
    pts[:, 1] = hi
    pts[:, 2] = torch.tensor([HI[0], 0.0, LO[2]], dtype=dtype)
    pts[:, 3] = torch.tensor([1.0 + 1e-6, 0.0, 0.5], dtype=dtype)
    pts[:, 4] = torch.tensor([0.0, -1.5, 0.5], dtype=dtype)
    pts[:, 5] = torch.tensor([float("nan"), 0.0, 0.5], dtype=dtype)
    pts[:, 6] = torch.tensor([0.0, float("inf"), 0.5], dtype=dtype)
    pts[:, 7] = torch.tensor([0.0, 0.0, -1e-9], dtype=dtype)
    return pts


def reference_corners(grid, points, map_ids):
    """Brute force: per point and level, the 8 corner row ids, lattice ids and weights."""
    k, n, _ = points.shape
    lo, hi = torch.tensor(LO, dtype=torch.float64), torch.tensor(HI, dtype=torch.float64)
    p = points.to(torch.float64)
    valid = torch.isfinite(p).all(-1) & (p >= lo).all(-1) & (p <= hi).all(-1)
    out = []
    for lvl, r in enumerate(grid.resolutions):
        shape = grid.lattice_shapes[lvl]
        u = torch.where(valid[..., None], (p - lo) / r, torch.zeros_like(p))
        base = u.floor().long()
        base = torch.minimum(base, torch.tensor(shape) - 2)
        frac = (u - base).clamp(0, 1)
        corners = torch.tensor(list(itertools.product((0, 1), repeat=3)))  # [8, 3]
        ijk = base[:, :, None, :] + corners  # [K, N, 8, 3]
        w = torch.where(corners.bool(), frac[:, :, None, :], 1 - frac[:, :, None, :]).prod(-1)
        w = w * valid[..., None]
        lattice = (ijk[..., 0] * shape[1] + ijk[..., 1]) * shape[2] + ijk[..., 2]
        if grid.hashed:
            terms = [ijk[..., a] * HASH_PRIMES[a] for a in range(3)]
            if grid.spatial_hash == "linear":
                h = terms[0] + terms[1] + terms[2]
            else:
                h = terms[0] ^ terms[1] ^ terms[2]
            rows = h % grid.table_size
        else:
            rows = lattice
        maps = torch.as_tensor(map_ids)[:, None, None].expand_as(rows)
        out.append((maps, rows, lattice, w))
    return valid, out


def reference_features(grid, points, map_ids, table=None):
    table = grid.table if table is None else table
    valid, levels = reference_corners(grid, points, map_ids)
    feats = []
    for lvl, (maps, rows, _, w) in enumerate(levels):
        t = table[:, grid.level_offsets[lvl] : grid.level_offsets[lvl + 1]]
        feats.append((t[maps, rows] * w[..., None].to(t.dtype)).sum(-2))
    return torch.cat(feats, -1), valid


@pytest.mark.parametrize("few_bags", [0, 10**9])  # both ways of building the corner tables
@pytest.mark.parametrize("hashed", [False, "xor", "linear"])
def test_matches_brute_force(hashed, few_bags, monkeypatch):
    monkeypatch.setattr(trilinear, "_FEW_BAGS", few_bags)
    grid = make_grid(bool(hashed), spatial_hash=hashed or "xor")
    pts = sample_points(3, 300)
    feats, valid = grid(pts)
    ref, ref_valid = reference_features(grid, pts, [0, 1, 2])
    assert feats.shape == (3, 300, grid.get_out_dim()) == (3, 300, 12)
    assert valid.tolist() == ref_valid.tolist()
    assert valid[:, :8].tolist() == [[True, True, True, False, False, False, False, False]] * 3
    assert_close(feats, ref)
    assert (feats[~valid] == 0).all()


def test_float32_close_to_float64():
    grid = make_grid(hashed=True)
    grid32 = make_grid(hashed=True).float()
    pts = sample_points(3, 200)
    assert_close(grid32(pts.float())[0], grid(pts)[0].float(), atol=1e-5, rtol=1e-5)


def test_map_ids_subset_and_single_map_points():
    grid = make_grid()
    pts = sample_points(3, 50)
    full, _ = grid(pts)
    sub, valid = grid(pts[[2, 0]], map_ids=[2, 0])
    assert_close(sub, full[[2, 0]])
    one, one_valid = grid(pts[1], map_ids=1)
    assert one.shape == (50, 12) and one_valid.shape == (50,)
    assert_close(one, full[1])
    tensor_ids, _ = grid(pts[[1, 1]], map_ids=torch.tensor([1, 1]))
    assert_close(tensor_ids, full[[1, 1]])


@pytest.mark.parametrize("hashed", [False, True])
def test_outside_and_nan_give_zero_and_no_gradient(hashed):
    grid = make_grid(hashed, num_maps=1)
    bad = torch.tensor(
        [
            [
                [1.01, 0.0, 0.5],
                [0.0, 0.0, 1.2],
                [-1.3, 0.5, 0.5],
                [float("nan")] * 3,
                [0.0, float("-inf"), 0.3],
                [0.2, 0.2, float("nan")],
            ]
        ],
        dtype=torch.float64,
    )
    feats, valid = grid(bad)
    assert not valid.any()
    assert (feats == 0).all()
    feats.sum().backward()
    assert grid.table.grad.is_sparse and grid.table.grad._nnz() == 0


@pytest.mark.parametrize("hashed", [False, True])
@pytest.mark.parametrize("sparse", [True, False])
def test_gradients_reach_only_touched_rows(hashed, sparse):
    grid = make_grid(hashed, sparse_grad=sparse)
    pts = sample_points(3, 40, seed=1)
    upstream = torch.randn(3, 40, grid.get_out_dim(), dtype=torch.float64)
    feats, valid = grid(pts)
    (feats * upstream).sum().backward()
    grad = grid.table.grad
    assert grad.is_sparse == sparse
    dense = grad.to_dense() if sparse else grad

    table = grid.table.detach().clone().requires_grad_()
    ref, _ = reference_features(grid, pts, [0, 1, 2], table=table)
    (ref * upstream).sum().backward()
    assert_close(dense, table.grad)

    # The rows listed are exactly the corners of the valid points.
    _, levels = reference_corners(grid, pts, [0, 1, 2])
    expected = set()
    for lvl, (maps, rows, _, _) in enumerate(levels):
        m, r = maps[valid], rows[valid] + grid.level_offsets[lvl]
        expected |= {(int(a), int(b)) for a, b in zip(m.flatten(), r.flatten(), strict=True)}
    if sparse:
        assert {tuple(i) for i in grad._indices().t().tolist()} == expected
    else:
        assert {tuple(i) for i in (dense != 0).any(-1).nonzero().tolist()} <= expected


def test_sparse_gradients_accumulate():
    grid = make_grid()
    pts_a, pts_b = sample_points(3, 20, seed=2), sample_points(3, 20, seed=3)
    grid(pts_a)[0].sum().backward()
    grid(pts_b)[0].pow(2).sum().backward()
    table = grid.table.detach().clone().requires_grad_()
    ref = reference_features(grid, pts_a, [0, 1, 2], table)[0].sum()
    ref = ref + reference_features(grid, pts_b, [0, 1, 2], table)[0].pow(2).sum()
    ref.backward()
    assert_close(grid.table.grad.to_dense(), table.grad)


@pytest.mark.parametrize("hashed", [False, True])
def test_plan_reads_the_same_features_and_gradients_as_forward(hashed):
    grid = make_grid(hashed=hashed, table_size=16)  # a small hashed table: rows collide
    pts, map_ids = sample_points(2, 40, seed=3), [2, 0]
    features, valid = grid(pts, map_ids)
    (features * torch.arange(features.shape[-1], dtype=features.dtype)).sum().backward()
    sparse = grid.table.grad.coalesce()
    touched = sparse.indices()[0] * grid.table.shape[1] + sparse.indices()[1]
    dense_grad = sparse.to_dense().view(-1, grid.features_per_level)

    plan = grid.plan(pts, map_ids)
    assert torch.equal(plan.valid, valid)
    assert torch.equal(plan.rows, touched)  # the rows a gradient step touches, ascending
    rows = grid.table.detach().view(-1, grid.features_per_level)[plan.rows].requires_grad_()
    planned = grid.interpolate(rows, plan)
    assert_close(planned, features)
    (planned * torch.arange(planned.shape[-1], dtype=planned.dtype)).sum().backward()
    assert_close(rows.grad, dense_grad[plan.rows])
    weights = torch.arange(features.shape[-1], dtype=features.dtype).expand_as(features)
    assert_close(grid.interpolate_grad(weights, plan), dense_grad[plan.rows])  # by hand
    with pytest.raises(ValueError, match="rows must have shape"):
        grid.interpolate(rows[1:], plan)
    with pytest.raises(ValueError, match="grad must have shape"):
        grid.interpolate_grad(weights[:, 1:], plan)


@pytest.mark.parametrize("hashed", [False, True])
def test_observed_marks_corner_vertices(hashed):
    grid = make_grid(hashed)
    pts = sample_points(3, 30, seed=4)
    grid.mark_observed(pts)
    valid, levels = reference_corners(grid, pts, [0, 1, 2])
    for lvl, (maps, _, lattice, _) in enumerate(levels):
        expected = torch.zeros_like(grid.observed_mask(lvl))
        expected[maps[valid], lattice[valid]] = True
        assert torch.equal(grid.observed_mask(lvl), expected)
    # The same marks from the forward pass; none from a plain forward.
    other = make_grid(hashed)
    other(pts)
    assert not other.observed.any()
    other(pts, observe=True)
    assert torch.equal(other.observed, grid.observed)
    subset = make_grid(hashed)
    subset.mark_observed(pts[2], map_ids=2)
    assert not subset.observed[:2].any()
    assert torch.equal(subset.observed[2], grid.observed[2])


@pytest.mark.parametrize("hashed", [False, "xor", "linear"])
def test_vertex_coords_read_their_rows(hashed):
    grid = make_grid(bool(hashed), spatial_hash=hashed or "xor")
    coords = grid.vertex_coords()
    nx, ny, nz = grid.lattice_shapes[-1]
    assert coords.shape == (nx * ny * nz, 3)
    i, j, k = 2, 3, 1
    assert_close(
        coords[(i * ny + j) * nz + k],
        torch.tensor(LO, dtype=torch.float64) + 0.17 * torch.tensor([i, j, k], dtype=torch.float64),
    )
    inside = grid.vertex_in_bounds()
    assert inside.sum() < inside.numel()  # the last lattice layer reaches past bounds_max
    feats, valid = grid(coords[None].expand(3, -1, -1))
    assert torch.equal(valid[0], inside)
    ids = torch.arange(coords.shape[0])
    rows = grid._hash_vertices(ids, 2) if hashed else ids
    finest = grid.level_table(-1)[:, rows]
    assert_close(feats[:, inside, -4:], finest[:, inside])


@pytest.mark.parametrize("hashed", [False, "xor", "linear"])
def test_vertex_features_are_the_masked_readout(hashed):
    grid = make_grid(hashed=bool(hashed), spatial_hash=hashed or "xor")
    grid.mark_observed(sample_points(3, 20, seed=6))
    for level in (0, -1):
        feats, mask = grid.vertex_features(level, map_ids=[2, 0])
        ref, inside = grid(grid.vertex_coords(level)[None].expand(3, -1, -1))
        assert feats.shape == (2, grid.vertices_per_level[level], 12)
        assert_close(feats, ref[[2, 0]])
        assert torch.equal(mask, inside[[2, 0]] & grid.observed_mask(level)[[2, 0]])
    assert 0 < mask.sum() < grid.observed_mask()[[2, 0]].sum()  # observed, but some past bounds
    # Differentiable like forward (the lattice lookup is cached, the table is read afresh).
    feats.square().sum().backward()
    by_vertices = grid.table.grad.to_dense()
    grid.table.grad = None
    grid(grid.vertex_coords()[None].expand(2, -1, -1), [2, 0])[0].square().sum().backward()
    assert_close(by_vertices, grid.table.grad.to_dense())
    with torch.no_grad():
        grid.table.add_(1.0)
    assert_close(grid.vertex_features(map_ids=[1])[0], grid(grid.vertex_coords(), 1)[0][None])
    grid.float()  # the cache follows the table's dtype (and device)
    assert grid.vertex_features(map_ids=[1])[0].dtype == torch.float32


def test_reset_maps_leaves_other_maps_bit_identical():
    grid = make_grid(init_scale=0.01)
    pts = sample_points(3, 30)
    grid.mark_observed(pts)
    before = grid.table.detach().clone()
    observed = grid.observed.clone()
    grid.reset_maps([1])
    assert torch.equal(grid.table[0], before[0]) and torch.equal(grid.table[2], before[2])
    assert torch.equal(grid.observed[[0, 2]], observed[[0, 2]])
    assert not grid.observed[1].any()
    assert grid.table[1].abs().max() <= 0.01 and not torch.equal(grid.table[1], before[1])
    zero = make_grid(init_scale=0.0)
    zero.reset_maps(0)
    assert (zero.table[0] == 0).all() and (zero.table[1] != 0).all()


@pytest.mark.parametrize("hashed", [False, True])
def test_export_and_prior_round_trip(hashed):
    grid = make_grid(hashed)
    pts = sample_points(3, 30, seed=5)
    grid.mark_observed(pts[0], map_ids=0)
    prior = grid.export_sparse(0)
    assert isinstance(prior, SparseMap) and prior.config == grid.config
    assert [r.numel() for r in prior.observed] == [
        int(grid.observed_mask(i)[0].sum()) for i in range(3)
    ]
    before = grid.table.detach().clone()
    grid.reset_maps([1, 2], prior)
    assert torch.equal(grid.table[0], before[0])
    assert torch.equal(grid.observed[1], grid.observed[0]) and torch.equal(
        grid.observed[2], grid.observed[0]
    )
    feats, valid = grid(pts[0][None].expand(3, -1, -1))
    assert_close(feats[1][valid[1]], feats[0][valid[0]], rtol=0, atol=0)
    # A list of priors (None: fresh) and a full-table copy.
    grid.reset_maps([2, 0], [prior, None])
    assert not grid.observed[0].any() and (grid.table[0] == 0).all()
    assert torch.equal(grid.observed[2], grid.observed[1])
    grid.reset_maps([1], before[[2]])
    assert torch.equal(grid.table[1], before[2]) and not grid.observed[1].any()


def test_prior_with_other_config_fails_with_fields():
    grid = make_grid()
    other = HashGridMap(LO, (1.0, 1.0, 2.0), (0.5, 0.3, 0.17), 4, dtype=torch.float64)
    with pytest.raises(
        ValueError, match=r"bounds_max: expected \(1.0, 1.0, 1.0\), found \(1.0, 1.0, 2.0\)"
    ):
        grid.reset_maps([0], other.export_sparse(0))


def test_state_dict_round_trip_and_from_config():
    grid = make_grid(hashed=True)
    grid.mark_observed(sample_points(3, 10))
    copy = HashGridMap.from_config(grid.config, num_maps=3, dtype=torch.float64)
    assert copy.config == grid.config
    copy.load_state_dict(grid.state_dict())
    assert torch.equal(copy.table, grid.table) and torch.equal(copy.observed, grid.observed)
    assert set(grid.state_dict()) == {"table", "observed"}


def test_empty_table_large_and_small():
    big = empty_table(2**23 + 5, dtype=torch.float32)  # above the huge-page threshold
    big.fill_(2.0)
    assert big.shape == (2**23 + 5,) and big.sum().item() == 2.0 * (2**23 + 5)
    assert empty_table(2, 3, dtype=torch.float64).dtype == torch.float64


def test_to_moves_every_buffer():
    grid = make_grid(hashed=True).to("meta")
    assert all(t.device.type == "meta" for t in [*grid.parameters(), *grid.buffers()])
    assert grid.config == GridConfig(LO, HI, (0.5, 0.3, 0.17), 4, True, 64)


@pytest.mark.gpu
@pytest.mark.parametrize("hashed", [False, True])
def test_cuda_matches_cpu(hashed):
    grid = make_grid(hashed)
    pts = sample_points(3, 100)
    feats, valid = grid(pts)
    feats.sum().backward()
    gpu = make_grid(hashed).cuda()
    gfeats, gvalid = gpu(pts.cuda())
    gfeats.sum().backward()
    assert_close(gfeats.cpu(), feats)
    assert torch.equal(gvalid.cpu(), valid)
    assert_close(gpu.table.grad.to_dense().cpu(), grid.table.grad.to_dense())


def test_bad_arguments():
    grid = make_grid()
    with pytest.raises(ValueError, match=r"\[K, N, 3\]"):
        grid(torch.zeros(3, 5, 2))
    with pytest.raises(ValueError, match="num_maps=3"):
        grid(torch.zeros(2, 5, 3))
    with pytest.raises(IndexError, match=r"map_ids must be in \[0, 3\)"):
        grid(torch.zeros(1, 5, 3), map_ids=[3])
    with pytest.raises(ValueError, match="int map_ids"):
        grid(torch.zeros(5, 3))
    with pytest.raises(ValueError, match="strictly decreasing"):
        HashGridMap(LO, HI, (0.1, 0.2))
    with pytest.raises(ValueError, match="power of two"):
        HashGridMap(LO, HI, hashed=True, table_size=1000)
    with pytest.raises(ValueError, match="bounds_max"):
        HashGridMap(LO, (1.0, -1.0, 1.0))
    with pytest.raises(IndexError, match="level"):
        grid.observed_mask(3)


def test_fits_a_smooth_field_through_the_decoder():
    """Grid + decoder pre-training on y(x) = normalised smooth 16-D field: cosine > 0.95."""
    torch.manual_seed(0)
    freqs = torch.randn(3, 16) * 2.0
    phase = torch.rand(16) * 6.28

    def field(x):
        return torch.nn.functional.normalize(torch.sin(x @ freqs + phase), dim=-1)

    grid = HashGridMap(LO, HI, (0.5, 0.25), 8)
    decoder = LatentDecoder(grid.get_out_dim(), 16, hidden_dim=32)
    opt_grid = RowSparseAdam(grid.parameters(), lr=0.05)
    opt_dec = torch.optim.Adam(decoder.parameters(), lr=3e-3)
    lo, hi = torch.tensor(LO), torch.tensor(HI)
    for _ in range(80):
        x = torch.rand(1, 256, 3) * (hi - lo) + lo
        feats, valid = grid(x)
        loss = cosine_loss(decoder(feats), field(x), valid)
        opt_grid.zero_grad()
        opt_dec.zero_grad()
        loss.backward()
        opt_grid.step()
        opt_dec.step()
    x = torch.rand(1, 2048, 3) * (hi - lo) + lo  # held-out points
    with torch.no_grad():
        cos = torch.nn.functional.cosine_similarity(decoder(grid(x)[0]), field(x), dim=-1)
    assert cos.mean() > 0.95


def test_vertices_on_the_upper_face_are_in_bounds():
    """-0.4 + 6 * 0.1 is 0.20000002 in float32: the face at bounds_max stays in the readout."""
    grid = HashGridMap((-0.4, -0.4, -0.02), (0.2, 0.4, 0.18), (0.2, 0.1), 2)
    assert int(grid.vertex_in_bounds(-1).sum()) == 7 * 9 * 3 == grid.vertices_per_level[-1]
    grid.mark_observed(torch.tensor([[0.15, 0.0, 0.05]]))  # a point in a cell of that face
    features, mask = grid.vertex_features(-1)
    assert int(mask.sum()) == 8


def test_spatial_hash_counts_only_for_hashed_grids():
    dense = GridConfig((0, 0, 0), (1, 1, 1), (0.5,), 4, False, None)
    assert (
        dense.differences(GridConfig((0, 0, 0), (1, 1, 1), (0.5,), 4, False, None, "linear")) == {}
    )
    xor = GridConfig((0, 0, 0), (1, 1, 1), (0.5,), 4, True, 64)
    linear = GridConfig((0, 0, 0), (1, 1, 1), (0.5,), 4, True, 64, "linear")
    assert xor.differences(linear) == {"spatial_hash": ("xor", "linear")}
    old_file = {k: v for k, v in linear.to_dict().items() if k != "spatial_hash"}
    assert GridConfig.from_dict(old_file).spatial_hash == "xor"  # written before the field: XOR
    with pytest.raises(ValueError, match="spatial_hash must be one of"):
        GridConfig((0, 0, 0), (1, 1, 1), (0.5,), 4, True, 64, "murmur")
