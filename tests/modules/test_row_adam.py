import pytest
import torch
from torch.testing import assert_close

from sbp_rl.modules.latent_map.hash_grid import HashGridMap
from sbp_rl.modules.latent_map.row_adam import RowSparseAdam

LO, HI = (-1.0, -1.0, 0.0), (1.0, 1.0, 1.0)


def sparse_grad(index, values, shape):
    return torch.sparse_coo_tensor(index, values, shape, check_invariants=True)


def make_grid(num_maps=3, hashed=False):
    torch.manual_seed(0)
    return HashGridMap(
        LO,
        HI,
        (0.5, 0.25),
        4,
        num_maps=num_maps,
        hashed=hashed,
        table_size=256,
        init_scale=0.1,
        dtype=torch.float64,
    )


def points(k, n, seed):
    g = torch.Generator().manual_seed(seed)
    lo, hi = torch.tensor(LO, dtype=torch.float64), torch.tensor(HI, dtype=torch.float64)
    return torch.rand(k, n, 3, generator=g, dtype=torch.float64) * (hi - lo) + lo


@pytest.mark.parametrize("layout", ["dense", "sparse_all_rows"])
def test_equals_adam_when_every_row_is_touched(layout):
    torch.manual_seed(0)
    a = torch.nn.Parameter(torch.randn(2, 5, 3, dtype=torch.float64))
    b = torch.nn.Parameter(a.detach().clone())
    ours, ref = (
        RowSparseAdam([a], lr=0.05, betas=(0.8, 0.99)),
        torch.optim.Adam([b], lr=0.05, betas=(0.8, 0.99)),
    )
    index = torch.cartesian_prod(torch.arange(2), torch.arange(5)).t()
    for _ in range(6):
        g = torch.randn(2, 5, 3, dtype=torch.float64)
        a.grad = g.clone() if layout == "dense" else sparse_grad(index, g.reshape(10, 3), a.shape)
        b.grad = g.clone()
        ours.step()
        ref.step()
    assert_close(a, b)


def test_only_touched_rows_change_and_bias_correction_is_per_row():
    p = torch.nn.Parameter(torch.zeros(1, 4, 2, dtype=torch.float64))
    opt = RowSparseAdam([p], lr=0.1)
    for _ in range(5):  # row 0 only, with a constant gradient
        p.grad = sparse_grad(
            torch.tensor([[0], [0]]), torch.ones(1, 2, dtype=torch.float64), p.shape
        )
        opt.step()
    assert (p[0, 1:] == 0).all()
    assert (opt.state[p]["exp_avg"][0, 1:] == 0).all()
    assert opt.state[p]["step"].tolist() == [[5, 0, 0, 0]]
    # Row 2 touched for the first time: an ordinary first Adam step of size lr; row 0 keeps moving.
    before = p.detach().clone()
    p.grad = sparse_grad(
        torch.tensor([[0, 0], [2, 0]]), torch.ones(2, 2, dtype=torch.float64), p.shape
    )
    opt.step()
    assert_close(p[0, 2], torch.full((2,), -0.1, dtype=torch.float64))
    assert (p[0, 0] < before[0, 0]).all()
    assert torch.equal(p[0, [1, 3]], before[0, [1, 3]])
    assert opt.state[p]["step"].tolist() == [[6, 0, 1, 0]]


def test_uncoalesced_gradients_are_summed():
    p = torch.nn.Parameter(torch.zeros(1, 3, 2, dtype=torch.float64))
    q = torch.nn.Parameter(torch.zeros(1, 3, 2, dtype=torch.float64))
    ones = torch.ones(2, 2, dtype=torch.float64)
    p.grad = sparse_grad(torch.tensor([[0, 0], [1, 1]]), ones, p.shape)  # row 1 twice
    q.grad = sparse_grad(torch.tensor([[0], [1]]), 2 * ones[:1], q.shape)
    RowSparseAdam([p], lr=0.1, betas=(0.5, 0.6)).step()
    RowSparseAdam([q], lr=0.1, betas=(0.5, 0.6)).step()
    assert_close(p, q)


@pytest.mark.parametrize("hashed", [False, True])
def test_batched_step_equals_per_map_steps(hashed):
    batched, single = make_grid(hashed=hashed), make_grid(hashed=hashed)
    opt_b, opt_s = (
        RowSparseAdam(batched.parameters(), lr=0.03),
        RowSparseAdam(single.parameters(), lr=0.03),
    )
    target = torch.randn(batched.get_out_dim(), dtype=torch.float64)
    for step in range(4):
        pts = points(3, 64, seed=step)
        opt_b.zero_grad()
        loss = ((batched(pts)[0] - target) ** 2).sum()
        loss.backward()
        opt_b.step()
        for m in range(3):
            opt_s.zero_grad()
            ((single(pts[m], map_ids=m)[0] - target) ** 2).sum().backward()
            opt_s.step()
    assert_close(batched.table, single.table)
    for key in ("exp_avg", "exp_avg_sq", "step"):
        assert_close(opt_b.state[batched.table][key], opt_s.state[single.table][key])


def test_reset_state_touches_only_given_maps():
    grid = make_grid()
    opt = RowSparseAdam(grid.parameters(), lr=0.03)
    for step in range(3):
        opt.zero_grad()
        grid(points(3, 32, seed=step))[0].pow(2).sum().backward()
        opt.step()
    state = {k: v.clone() for k, v in opt.state[grid.table].items()}
    opt.reset_state([1])
    new = opt.state[grid.table]
    for key in ("exp_avg", "exp_avg_sq", "step"):
        assert torch.equal(new[key][[0, 2]], state[key][[0, 2]])
        assert (new[key][1] == 0).all()
    assert (state["step"][1] > 0).any()
    # After a reset the map steps like a fresh optimiser would.
    fresh_grid = make_grid()
    with torch.no_grad():
        fresh_grid.table.copy_(grid.table)
    fresh = RowSparseAdam(fresh_grid.parameters(), lr=0.03)
    pts = points(1, 32, seed=9)
    for g, o in ((grid, opt), (fresh_grid, fresh)):
        o.zero_grad()
        g(pts, map_ids=[1])[0].pow(2).sum().backward()
        o.step()
    assert_close(grid.table[1], fresh_grid.table[1])
    opt.reset_state(torch.tensor([0, 2]))
    assert (opt.state[grid.table]["step"][[0, 2]] == 0).all()


def test_state_dict_round_trip():
    grid = make_grid()
    opt = RowSparseAdam(grid.parameters(), lr=0.03)
    grid(points(3, 16, seed=0))[0].sum().backward()
    opt.step()
    other = RowSparseAdam(grid.parameters(), lr=0.5)
    other.load_state_dict(opt.state_dict())
    assert other.param_groups[0]["lr"] == 0.03
    for key, value in opt.state[grid.table].items():
        assert torch.equal(other.state[grid.table][key], value)
        assert other.state[grid.table][key].dtype == value.dtype


def test_bad_arguments():
    with pytest.raises(ValueError, match="at least 2 dims"):
        RowSparseAdam([torch.nn.Parameter(torch.zeros(3))])
    with pytest.raises(ValueError, match="betas"):
        RowSparseAdam([torch.nn.Parameter(torch.zeros(3, 2))], betas=(1.0, 0.9))
    p = torch.nn.Parameter(torch.zeros(2, 3, 2))
    p.grad = sparse_grad(torch.tensor([[0]]), torch.ones(1, 3, 2), p.shape)
    with pytest.raises(ValueError, match="sparse_dim == 2"):
        RowSparseAdam([p]).step()
    opt = RowSparseAdam([p])
    p.grad = torch.ones_like(p)
    opt.step()
    with pytest.raises(IndexError, match="map_ids"):
        opt.reset_state([2])


@pytest.mark.parametrize("hashed", [False, True])
def test_fit_rows_equals_repeated_backward_and_step(hashed):
    decoder = torch.nn.Sequential(torch.nn.Linear(8, 16), torch.nn.ReLU(), torch.nn.Linear(16, 5))
    decoder = decoder.double().requires_grad_(False)
    pts = points(2, 30, seed=4)
    pts[0, :4] = float("nan")  # invalid points read nothing and touch nothing
    targets = torch.randn(2, 30, 5, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    map_ids = [2, 0]

    def loss_of(features):
        return (1 - torch.nn.functional.cosine_similarity(decoder(features), targets, dim=-1)).sum()

    stepped, fitted = make_grid(hashed=hashed), make_grid(hashed=hashed)
    opt_a, opt_b = RowSparseAdam([stepped.table], lr=0.05), RowSparseAdam([fitted.table], lr=0.05)
    for opt, grid in ((opt_a, stepped), (opt_b, fitted)):  # some history on other rows first
        grid(points(3, 10, seed=9))[0].square().sum().backward()
        opt.step()
        opt.zero_grad()
    for _ in range(6):
        loss_of(stepped(pts, map_ids)[0]).backward()
        opt_a.step()
        opt_a.zero_grad()
    plan = fitted.plan(pts, map_ids)
    last = opt_b.fit_rows(
        fitted.table, plan.rows, lambda rows: loss_of(fitted.interpolate(rows, plan)), 6
    )
    assert_close(fitted.table, stepped.table)
    for key in ("exp_avg", "exp_avg_sq", "step"):
        assert_close(opt_b.state[fitted.table][key], opt_a.state[stepped.table][key])
    assert last.requires_grad is False and last > 0
    with pytest.raises(ValueError, match="not a parameter"):
        opt_b.fit_rows(torch.nn.Parameter(torch.zeros(2, 3)), plan.rows, loss_of, 1)
