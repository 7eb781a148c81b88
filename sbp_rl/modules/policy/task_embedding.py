"""Task embeddings: learnable per ``task_id`` (RL) or projected text embeddings of the command (BC)."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
import torch.nn.functional as F
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torch import nn

from sbp_rl.keys import TASK_EMBEDDING, TASK_ID

__all__ = ["CommandEmbedding", "TaskEmbedding", "make_task_embedding_module"]


def _check_task_id(task_id: torch.Tensor, name: str) -> None:
    if task_id.dtype not in (torch.int64, torch.int32, torch.int16, torch.uint8):
        raise ValueError(f"{name}: task_id must be an integer tensor, got {task_id.dtype}.")


def _lookup(table: torch.Tensor, task_id: torch.Tensor, name: str) -> torch.Tensor:
    """Rows of ``table`` for ``task_id``; no host sync (vmap- and CUDA-friendly).

    Out-of-range ids raise an ``IndexError`` naming the valid range on CPU; on CUDA they trigger
    the usual device-side assertion.
    """
    _check_task_id(task_id, name)
    try:
        return F.embedding(task_id.long(), table)
    except IndexError as err:
        raise IndexError(
            f"{name}: task_id must lie in [0, {table.shape[0] - 1}] ({table.shape[0]} tasks)."
        ) from err


class TaskEmbedding(nn.Module):
    """A learnable embedding per task id: ``task_id [...]`` (int) to ``[..., dim]``.

    Args:
        num_tasks (int): number of task ids.
        dim (int): embedding size ``E``.

    Keyword Args:
        device (torch.device, optional): device of the table. Defaults to ``None``.
        dtype (torch.dtype, optional): dtype of the table. Defaults to ``None``.

    Examples:
        >>> import torch
        >>> emb = TaskEmbedding(num_tasks=3, dim=8)
        >>> emb(torch.tensor([0, 2])).shape
        torch.Size([2, 8])
    """

    def __init__(
        self,
        num_tasks: int,
        dim: int,
        *,
        device: torch.device | str | None = None,
        dtype: torch.dtype | None = None,
    ) -> None:
        super().__init__()
        if num_tasks < 1 or dim < 1:
            raise ValueError(f"num_tasks and dim must be >= 1, got {num_tasks} and {dim}.")
        self.num_tasks = num_tasks
        self.out_dim = dim
        self.table = nn.Embedding(num_tasks, dim, device=device, dtype=dtype)

    def get_out_dim(self) -> int:
        """Size of the embedding."""
        return self.out_dim

    def forward(self, task_id: torch.Tensor) -> torch.Tensor:
        """Embed ``task_id [...]`` into ``[..., dim]``."""
        return _lookup(self.table.weight, task_id, type(self).__name__)


class CommandEmbedding(nn.Module):
    """A fixed table of command text embeddings, indexed by task id, projected by a learnable linear.

    ``embedding = W @ table[task_id] + b``: the table ``[num_tasks, k]`` holds one text embedding
    per task command (saved in the ``state_dict``, never trained). Build it from a text encoder
    with :meth:`from_text_encoder`, or pass precomputed embeddings.

    Args:
        table (torch.Tensor): ``[num_tasks, k]`` command embeddings.
        dim (int): output size ``E``.

    Keyword Args:
        device (torch.device, optional): device of the table and projection. Defaults to ``None``.
        dtype (torch.dtype, optional): dtype of the table and projection. Defaults to ``None``.

    Examples:
        >>> import torch
        >>> fake_text_encoder = lambda texts: torch.stack([torch.full((4,), float(len(t))) for t in texts])
        >>> emb = CommandEmbedding.from_text_encoder(
        ...     fake_text_encoder, ["pick the red cube", "open the drawer"], dim=8
        ... )
        >>> emb.table.shape, emb(torch.tensor([1, 0, 1])).shape
        (torch.Size([2, 4]), torch.Size([3, 8]))
    """

    def __init__(
        self,
        table: torch.Tensor,
        dim: int,
        *,
        device: torch.device | str | None = None,
        dtype: torch.dtype | None = None,
    ) -> None:
        super().__init__()
        if table.ndim != 2 or table.shape[0] < 1:
            raise ValueError(f"table must have shape [num_tasks, k], got {list(table.shape)}.")
        dtype = dtype or (table.dtype if table.is_floating_point() else None)
        self.num_tasks = table.shape[0]
        self.out_dim = dim
        self.register_buffer("table", table.detach().to(device=device, dtype=dtype).clone())
        self.proj = nn.Linear(table.shape[1], dim, device=device, dtype=self.table.dtype)

    @classmethod
    def from_text_encoder(
        cls,
        text_encoder: Callable[[list[str]], torch.Tensor],
        commands: Sequence[str],
        dim: int,
        *,
        device: torch.device | str | None = None,
        dtype: torch.dtype | None = None,
    ) -> CommandEmbedding:
        """Embed the commands (one per task id, in order) once with ``text_encoder``.

        Args:
            text_encoder (Callable[[list[str]], torch.Tensor]): maps ``n`` strings to ``[n, k]``
                (e.g. :class:`sbp_rl.modules.encoders.text.TextEncoder`).
            commands (Sequence[str]): the command of each task id.
            dim (int): output size ``E``.
        """
        commands = list(commands)
        if not commands or not all(isinstance(c, str) for c in commands):
            raise ValueError(f"commands must be a non-empty sequence of strings, got {commands!r}.")
        with torch.no_grad():
            table = torch.as_tensor(text_encoder(commands))
        if table.shape[0] != len(commands) or table.ndim != 2:
            raise ValueError(
                f"text_encoder must return [{len(commands)}, k] for {len(commands)} commands, "
                f"got {list(table.shape)}."
            )
        return cls(table, dim, device=device, dtype=dtype)

    def get_out_dim(self) -> int:
        """Size of the embedding."""
        return self.out_dim

    def forward(self, task_id: torch.Tensor) -> torch.Tensor:
        """Embed ``task_id [...]`` into ``[..., dim]``."""
        return self.proj(_lookup(self.table, task_id, type(self).__name__))


def make_task_embedding_module(
    embedding: nn.Module, *, in_key: NestedKey = TASK_ID, out_key: NestedKey = TASK_EMBEDDING
) -> TensorDictModule:
    """Wrap a task embedding as a TensorDictModule ``("extra", "task_id")`` -> ``"task_embedding"``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> module = make_task_embedding_module(TaskEmbedding(3, 4))
        >>> td = TensorDict({"extra": {"task_id": torch.tensor([0, 2])}}, [2])
        >>> module(td)["task_embedding"].shape
        torch.Size([2, 4])
    """
    return TensorDictModule(embedding, in_keys=[in_key], out_keys=[out_key])
