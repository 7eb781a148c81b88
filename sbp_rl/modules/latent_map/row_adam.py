"""Lazy, row-sparse Adam with per-row state, for large feature tables such as :class:`HashGridMap`."""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence

import torch
from torch import Tensor

from sbp_rl.modules.latent_map.huge_pages import empty_table

__all__ = ["RowSparseAdam"]


class RowSparseAdam(torch.optim.Optimizer):
    """Adam that updates only the rows present in each step's gradient (lazy Adam).

    A parameter of shape ``[*rows, c]`` (at least 2-D, contiguous) is a set of rows of size ``c``;
    for a :class:`~sbp_rl.modules.latent_map.hash_grid.HashGridMap` table ``[num_maps, R, c]`` a row is one
    ``(map, row)`` pair. A sparse COO gradient with ``sparse_dim = dim - 1`` (what the grid's
    backward produces) touches the rows it lists; a dense gradient touches every row. A step costs
    in proportion to the rows touched, not to the size of the table.

    How it differs from dense :class:`torch.optim.Adam`:

    * Untouched rows do not move: their moments are neither decayed nor applied (dense Adam keeps
      moving every row from stale momentum, and on a row-sparse problem spends its time there).
    * Bias correction is per row: each row keeps its own step count ``t_r`` (the steps in which it
      was touched) and uses ``1 - beta ** t_r``. A row touched for the first time after many
      steps therefore takes an ordinary first Adam step (``~lr``), whatever the map's age.
    * Because all state is per row, maps (dim 0) are independent: stepping all maps at once equals
      stepping each map separately, and :meth:`reset_state` clears one map's moments and counts
      without touching the others.
    * When every row is touched in every step (e.g. dense gradients) the update equals
      :class:`torch.optim.Adam` (no weight decay, no AMSGrad).

    State per parameter: ``exp_avg`` and ``exp_avg_sq`` (shaped like the parameter) and ``step``
    (int32, shaped ``[*rows]``); rows with ``step == 0`` hold zero moments.

    Args:
        params (Iterable): parameters or parameter groups.
        lr (float): learning rate. Defaults to ``1e-3``.
        betas (tuple[float, float]): moment decay rates. Defaults to ``(0.9, 0.999)``.
        eps (float): denominator term. Defaults to ``1e-8``.

    Examples:
        >>> import torch
        >>> table = torch.nn.Parameter(torch.zeros(2, 4, 3))  # 2 maps x 4 rows x 3 features
        >>> opt = RowSparseAdam([table], lr=0.1)
        >>> index = torch.tensor([[0, 1], [2, 0]])  # rows (map 0, row 2) and (map 1, row 0)
        >>> table.grad = torch.sparse_coo_tensor(index, torch.ones(2, 3), table.shape,
        ...                                      check_invariants=True)
        >>> opt.step()
        >>> (table != 0).any(-1).nonzero().tolist()
        [[0, 2], [1, 0]]
        >>> opt.reset_state([1])
        >>> opt.state[table]["step"].tolist()
        [[0, 0, 1, 0], [0, 0, 0, 0]]
    """

    def __init__(
        self,
        params: Iterable[Tensor] | Iterable[dict],
        lr: float = 1e-3,
        betas: tuple[float, float] = (0.9, 0.999),
        eps: float = 1e-8,
    ) -> None:
        if not lr >= 0.0:
            raise ValueError(f"lr must be >= 0, got {lr}.")
        if not (0.0 <= betas[0] < 1.0 and 0.0 <= betas[1] < 1.0):
            raise ValueError(f"betas must be in [0, 1), got {betas}.")
        if not eps >= 0.0:
            raise ValueError(f"eps must be >= 0, got {eps}.")
        super().__init__(params, {"lr": lr, "betas": tuple(betas), "eps": eps})
        for group in self.param_groups:
            for p in group["params"]:
                if p.dim() < 2:
                    raise ValueError(
                        f"RowSparseAdam needs parameters of at least 2 dims [*rows, c], got shape "
                        f"{tuple(p.shape)}; use torch.optim.Adam for vectors."
                    )

    def _state(self, p: Tensor) -> dict:
        state = self.state[p]
        if not state:
            state["step"] = torch.zeros(p.shape[:-1], dtype=torch.int32, device=p.device)
            for key in ("exp_avg", "exp_avg_sq"):  # huge pages for big tables (random rows)
                state[key] = empty_table(*p.shape, dtype=p.dtype, device=p.device).zero_()
        elif state["step"].device != p.device:  # e.g. after load_state_dict onto another device
            state["step"] = state["step"].to(p.device)
        return state

    @torch.no_grad()
    def step(self, closure: Callable[[], float] | None = None) -> float | None:  # type: ignore[override]
        """Update the rows touched by each parameter's gradient.

        Args:
            closure (Callable, optional): re-evaluates the model and returns the loss.
        """
        loss = None
        if closure is not None:
            with torch.enable_grad():
                loss = closure()
        for group in self.param_groups:
            lr, (beta1, beta2), eps = group["lr"], group["betas"], group["eps"]
            for p in group["params"]:
                if p.grad is None:
                    continue
                if not p.is_contiguous():
                    raise ValueError("RowSparseAdam needs contiguous parameters.")
                state = self._state(p)
                c = p.shape[-1]
                param, m, v = (
                    p.view(-1, c),
                    state["exp_avg"].view(-1, c),
                    state["exp_avg_sq"].view(-1, c),
                )
                steps = state["step"].view(-1)
                grad = p.grad
                if grad.is_sparse:
                    if grad.sparse_dim() != p.dim() - 1:
                        raise ValueError(
                            f"sparse gradients must have sparse_dim == {p.dim() - 1} (rows) for a "
                            f"parameter of shape {tuple(p.shape)}, got {grad.sparse_dim()}."
                        )
                    rows, g = _unique_rows(grad, p.shape[:-1])
                    t = steps.index_select(0, rows) + 1
                    steps.index_copy_(0, rows, t)
                    p_rows, m_rows, v_rows = (x.index_select(0, rows) for x in (param, m, v))
                    scales = _bias_corrections(t, lr, beta1, beta2, p.dtype)
                    _adam_step_(p_rows, m_rows, v_rows, g, scales, beta1, beta2, eps)
                    for x, x_rows in ((param, p_rows), (m, m_rows), (v, v_rows)):
                        x.index_copy_(0, rows, x_rows)
                else:
                    g = grad.reshape(-1, c)
                    steps.add_(1)
                    scales = _bias_corrections(steps, lr, beta1, beta2, p.dtype)
                    _adam_step_(param, m, v, g, scales, beta1, beta2, eps)
        return loss

    @torch.no_grad()
    def fit_rows(
        self,
        param: Tensor,
        rows: Tensor,
        loss_fn: Callable[[Tensor], Tensor] | Callable[[Tensor], tuple[Tensor, Tensor]],
        num_steps: int,
        *,
        returns_grad: bool = False,
    ) -> Tensor:
        """``num_steps`` steps on the rows ``rows`` of ``param`` alone, for a loss that reads only them.

        Equal to ``num_steps`` rounds of ``loss.backward(); step()`` when each round's gradient
        touches exactly ``rows`` (e.g. the same points every round: :meth:`HashGridMap.plan
        <sbp_rl.modules.latent_map.hash_grid.HashGridMap.plan>`), but the rows, their moments and step counts
        are gathered once, stepped as small dense tensors and written back once, so a step costs
        the loss and a few ops on ``[R, c]``, not a sparse gradient of the whole table.

        Args:
            param (Tensor): a parameter of this optimiser, ``[*rows, c]``.
            rows (Tensor): ``[R]`` distinct flat row ids into ``param.view(-1, c)``.
            loss_fn (Callable): maps the gathered rows ``[R, c]`` (a leaf that requires grad) to a
                scalar loss; with ``returns_grad``, maps the rows (no grad) to the loss and its
                gradient ``[R, c]`` computed by hand (e.g. with
                :meth:`~sbp_rl.modules.latent_map.decoder.LatentDecoder.cosine_objective`).
            num_steps (int): optimiser steps.

        Keyword Args:
            returns_grad (bool): ``loss_fn`` gives ``(loss, grad)`` itself, no autograd. Defaults
                to ``False``.

        Returns:
            Tensor: the loss of the last step (detached).

        Examples:
            >>> import torch
            >>> table = torch.nn.Parameter(torch.zeros(1, 4, 2))
            >>> opt = RowSparseAdam([table], lr=0.1)
            >>> loss = opt.fit_rows(table, torch.tensor([1, 3]), lambda r: (r - 1).square().sum(), 3)
            >>> (table[0, :, 0] * 1000).round().tolist(), opt.state[table]["step"].tolist()
            ([0.0, 298.0, 0.0, 298.0], [[0, 3, 0, 3]])
        """
        group = next((g for g in self.param_groups if any(p is param for p in g["params"])), None)
        if group is None:
            raise ValueError("param is not a parameter of this optimiser.")
        if not param.is_contiguous():
            raise ValueError("RowSparseAdam needs contiguous parameters.")
        lr, (beta1, beta2), eps = group["lr"], group["betas"], group["eps"]
        state = self._state(param)
        c = param.shape[-1]
        flat, m, v = (t.view(-1, c) for t in (param, state["exp_avg"], state["exp_avg_sq"]))
        steps = state["step"].view(-1)
        rows = rows.to(device=param.device, dtype=torch.long)
        local = flat.index_select(0, rows).requires_grad_(not returns_grad)
        m_rows, v_rows, t = (
            m.index_select(0, rows),
            v.index_select(0, rows),
            steps.index_select(0, rows),
        )
        # Every row takes each of the num_steps steps: all bias corrections at once.
        ahead = torch.arange(1, num_steps + 1, device=t.device, dtype=t.dtype)
        step_size, bc2_sqrt = _bias_corrections(t + ahead[:, None], lr, beta1, beta2, param.dtype)
        loss = param.new_zeros(())
        for k in range(num_steps):
            if returns_grad:
                loss, grad = loss_fn(local)
            else:
                with torch.enable_grad():
                    loss = loss_fn(local)
                    (grad,) = torch.autograd.grad(loss, local)
            _adam_step_(local, m_rows, v_rows, grad, (step_size[k], bc2_sqrt[k]), beta1, beta2, eps)
        flat.index_copy_(0, rows, local.detach())
        m.index_copy_(0, rows, m_rows)
        v.index_copy_(0, rows, v_rows)
        steps.index_copy_(0, rows, t + num_steps)
        return loss.detach()

    @torch.no_grad()
    def reset_state(self, map_ids: Tensor | Sequence[int] | int) -> None:
        """Clear the moments and step counts of the given indices along dim 0 (the maps).

        Cost is proportional to the rows those maps have touched (found from the step counts).

        Args:
            map_ids (Tensor | Sequence[int] | int): indices along dim 0 of every parameter.
        """
        for group in self.param_groups:
            for p in group["params"]:
                state = self.state.get(p)
                if not state:
                    continue
                state = self._state(p)
                ids = torch.as_tensor(map_ids, dtype=torch.long, device=p.device).reshape(-1)
                if ids.numel() and (int(ids.min()) < 0 or int(ids.max()) >= p.shape[0]):
                    raise IndexError(f"map_ids must be in [0, {p.shape[0]}), got {ids.tolist()}.")
                steps = state["step"].view(p.shape[0], -1)
                m = state["exp_avg"].view(p.shape[0], -1, p.shape[-1])
                v = state["exp_avg_sq"].view(p.shape[0], -1, p.shape[-1])
                for i in ids.tolist():
                    rows = steps[i].nonzero().flatten()
                    steps[i].index_fill_(0, rows, 0)
                    m[i].index_fill_(0, rows, 0.0)
                    v[i].index_fill_(0, rows, 0.0)


def _linear_rows(indices: Tensor, row_shape: torch.Size) -> Tensor:
    """Row-major linear row ids of sparse ``indices`` ``[s, U]`` over ``row_shape``."""
    rows = indices[0]
    for d in range(1, indices.shape[0]):
        rows = rows * row_shape[d] + indices[d]
    return rows


def _unique_rows(grad: Tensor, row_shape: torch.Size) -> tuple[Tensor, Tensor]:
    """Linear row ids and values of a sparse gradient, each row once.

    Autograd drops the ``is_coalesced`` flag when it stores a gradient, so strictly increasing
    ids (what :class:`HashGridMap` produces) are recognised in O(U) instead of re-sorted.
    """
    if not grad.is_coalesced():
        rows = _linear_rows(grad._indices(), row_shape)
        if rows.numel() < 2 or bool((rows[1:] > rows[:-1]).all()):
            return rows, grad._values()
        grad = grad.coalesce()
    return _linear_rows(grad._indices(), row_shape), grad._values()


def _bias_corrections(
    t: Tensor, lr: float, beta1: float, beta2: float, dtype: torch.dtype
) -> tuple[Tensor, Tensor]:
    """Per-row Adam scales for step counts ``t`` ``[..., n]`` (already incremented): the step size
    ``-lr / (1 - beta1 ** t)`` and ``sqrt(1 - beta2 ** t)``, each ``[..., n, 1]`` in ``dtype``."""
    t = t.to(torch.float64)
    step_size = -lr / (1.0 - torch.pow(beta1, t))
    bc2_sqrt = (1.0 - torch.pow(beta2, t)).sqrt_()
    return step_size.to(dtype)[..., None], bc2_sqrt.to(dtype)[..., None]


def _adam_step_(
    p: Tensor,
    m: Tensor,
    v: Tensor,
    g: Tensor,
    scales: tuple[Tensor, Tensor],
    beta1: float,
    beta2: float,
    eps: float,
) -> None:
    """One Adam step of rows ``p`` ``[n, c]`` in place: moments ``m``, ``v`` take the gradient ``g``,
    then ``p += step_size * m / (sqrt(v) / bc2_sqrt + eps)``, with ``scales = (step_size,
    bc2_sqrt)`` from :func:`_bias_corrections`."""
    step_size, bc2_sqrt = scales
    m.lerp_(g, 1.0 - beta1)
    v.mul_(beta2).addcmul_(g, g, value=1.0 - beta2)
    denom = v.sqrt().div_(bc2_sqrt).add_(eps)
    p.addcdiv_(m * step_size, denom)
