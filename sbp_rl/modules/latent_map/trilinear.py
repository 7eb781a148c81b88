"""The trilinear gather of a grid's rows and its row-sparse backward: :class:`HashGridMap`'s kernels.

Written by hand because no library gathers 8 weighted rows per point with a row-sparse gradient
on CPU: the forward is one ``F.embedding_bag(mode="sum")`` over all levels and maps; the backward
sorts the touched row ids once and reduces each row's contributions with a second
``embedding_bag``, so the gradient is never a dense tensor the size of the table.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor
from torch.autograd.function import once_differentiable

__all__ = ["RowPlan", "TrilinearGather", "corner_table", "row_sparse_grad"]

# Below this many bags, corner tables are built with 3 broadcast ops instead of 12 contiguous ones.
_FEW_BAGS = 512


def row_sparse_grad(
    ids: Tensor, weights: Tensor, valid: Tensor, grad_bags: Tensor
) -> tuple[Tensor, Tensor]:
    """Unique rows and summed row gradients of ``sum_j weights[b, j] * table[ids[b, j]]``.

    ``ids``/``weights`` are ``[B, 8]``; ``valid`` ``[P]`` marks the points (``B = P * L`` bags in
    point-major order) whose bags count; ``grad_bags`` is ``[B, c]``. The ids are sorted once (int32
    when they fit); each row's contributions are then reduced by an ``embedding_bag`` over the sorted
    order, which needs no ``[8 B, c]`` temporary.
    """
    flat = ids.reshape(-1)
    n_valid = int(valid.sum())
    per_point = flat.numel() // valid.numel()
    if n_valid < valid.numel():
        keep = valid[:, None].expand(valid.numel(), per_point).reshape(-1)
        flat = flat.masked_fill(~keep, torch.iinfo(flat.dtype).max)
    sorted_ids, perm = torch.sort(flat, stable=True)
    if n_valid < valid.numel():
        sorted_ids, perm = sorted_ids[: n_valid * per_point], perm[: n_valid * per_point]
    rows, counts = torch.unique_consecutive(sorted_ids, return_counts=True)
    offsets = counts.cumsum(0) - counts
    row_grads = F.embedding_bag(
        perm >> 3,  # entry index -> bag index (8 entries per bag)
        grad_bags,
        offsets,
        per_sample_weights=weights.reshape(-1).index_select(0, perm),
        mode="sum",
    )
    return rows.long(), row_grads


def corner_table(op: Any, t0: Tensor, t1: Tensor) -> Tensor:
    """``[P * L, 8]`` corner values ``op(op(x_i, y_j), z_k)`` from per-axis terms ``[3, L, P]``.

    ``t0``/``t1`` hold each axis's term for the lower/upper corner; column ``4 i + 2 j + k`` is
    corner ``(i, j, k)``; rows are point-major bags ``p * L + l``.
    """
    num_levels, num_points = t0.shape[1:]
    out = torch.empty(num_points, num_levels, 8, dtype=t0.dtype, device=t0.device)
    if num_points * num_levels <= _FEW_BAGS:  # per-op overhead dominates: 3 broadcast ops
        t = torch.stack((t0, t1), -1)  # [3, L, P, 2]
        xy = op(t[0, ..., :, None], t[1, ..., None, :])  # [L, P, 2, 2]
        view5 = out.view(num_points, num_levels, 2, 2, 2).permute(1, 0, 2, 3, 4)
        op(xy[..., None], t[2, ..., None, None, :], out=view5)
        return out.view(num_points * num_levels, 8)
    view = out.permute(1, 0, 2)  # [L, P, 8], written through with contiguous [L, P] inputs
    axes = [(t0[a], t1[a]) for a in range(3)]
    for i in range(2):
        for j in range(2):
            xy = op(axes[0][i], axes[1][j])
            for k in range(2):
                op(xy, axes[2][k], out=view[:, :, 4 * i + 2 * j + k])
    return out.view(num_points * num_levels, 8)


class RowPlan(NamedTuple):
    """What a fixed set of points reads from a :class:`HashGridMap`: for many steps on the same points.

    Built once by :meth:`HashGridMap.plan`; :meth:`HashGridMap.interpolate` then reads the points'
    features from the gathered rows alone (``table.view(-1, c)[rows]``), with no locating, hashing
    or sorting per step.

    Attributes:
        rows (Tensor): ``[R]`` int64, the distinct flat rows (into ``table.view(-1, c)``) that the
            valid points' corners read, ascending: the rows a gradient step on these points touches.
        local_ids (Tensor): ``[B, 8]`` indices into ``rows`` of each bag's corners (``B = K * N * L``
            bags, point-major); invalid points read row 0 with weight 0.
        weights (Tensor): ``[B, 8]`` trilinear weights, zero for invalid points.
        valid (Tensor): ``[K, N]`` bool, the points in bounds and finite.
    """

    rows: Tensor
    local_ids: Tensor
    weights: Tensor
    valid: Tensor


class TrilinearGather(torch.autograd.Function):
    """``out[b] = sum_j w[b, j] * table[ids[b, j]]`` with a row-sparse (or dense) table gradient."""

    @staticmethod
    def forward(  # type: ignore[override]
        ctx: Any, table: Tensor, ids: Tensor, weights: Tensor, valid: Tensor, sparse: bool
    ) -> Tensor:
        c = table.shape[-1]
        # detach(): with a weight that requires grad, ATen runs the slower training kernel.
        out = F.embedding_bag(
            ids, table.detach().view(-1, c), per_sample_weights=weights, mode="sum"
        )
        ctx.save_for_backward(ids, weights, valid)
        ctx.table_shape = table.shape
        ctx.sparse = sparse
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx: Any, grad_out: Tensor) -> tuple[Tensor | None, None, None, None, None]:
        if not ctx.needs_input_grad[0]:
            return None, None, None, None, None
        ids, weights, valid = ctx.saved_tensors
        shape = ctx.table_shape
        c = shape[-1]
        rows, row_grads = row_sparse_grad(ids, weights, valid, grad_out.reshape(-1, c))
        if ctx.sparse:
            per_map = shape[1]
            index = torch.stack((rows // per_map, rows % per_map))
            grad = torch.sparse_coo_tensor(
                index, row_grads, shape, is_coalesced=True, check_invariants=False
            )
        else:
            grad = row_grads.new_zeros(shape)
            grad.view(-1, c).index_copy_(0, rows, row_grads)
        return grad, None, None, None, None
