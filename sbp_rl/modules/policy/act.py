"""ACT-style action chunking (Zhao et al. 2023) over the policy's embedding tokens.

Its loss is :class:`sbp_rl.objectives.ACTLoss`.

Differences from ACT: no CVAE (the style variable ``z`` is dropped, a deterministic policy), and
the observation tokens are the library's features (image features, proprioception, task
embedding, map token) rather than ResNet feature maps: each input key becomes one token (a
``[..., E]`` vector) or a set of tokens (a ``[..., N, E]`` sequence, e.g. uplifted image patches)
through its own linear projection plus a learned token-type embedding. Separate tokens let the
encoder attend across modalities (rather than reading one concatenated vector), and the map token
enters without the RL gate. Sequences may carry 3D positions: the encoder then rotates queries
and keys by 3D RoPE (:mod:`sbp_rl.modules.points.rope3d`), so attention among positioned tokens depends
only on their relative offsets.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn

from sbp_rl.keys import IMAGE_FEATURES, MAP_TOKEN, PROPRIO, TASK_EMBEDDING
from sbp_rl.modules.points.rope3d import RoPETransformerEncoder

__all__ = ["ACTPolicy", "TemporalEnsemble", "chunk_step_weights"]


def chunk_step_weights(
    chunk_size: int,
    decay: float,
    *,
    device: torch.device | str | None = None,
    dtype: torch.dtype | None = None,
) -> torch.Tensor:
    """Weights ``exp(-decay * i)`` of the future steps ``i = 0 .. chunk_size - 1``.

    Args:
        chunk_size (int): number of steps ``H``.
        decay (float): ``decay`` in ``exp(-decay * i)``; ``0`` weighs every step alike.

    Keyword Args:
        device (torch.device, optional): device of the result. Defaults to ``None``.
        dtype (torch.dtype, optional): dtype of the result. Defaults to the default dtype.

    Returns:
        torch.Tensor: ``[chunk_size]`` weights, the first one ``1``.

    Examples:
        >>> chunk_step_weights(4, 0.5)
        tensor([1.0000, 0.6065, 0.3679, 0.2231])
    """
    steps = torch.arange(chunk_size, device=device, dtype=dtype or torch.get_default_dtype())
    return torch.exp(-decay * steps)


class ACTPolicy(TensorDictModuleBase):
    """Transformer encoder-decoder predicting an action chunk ``[..., H, A]`` from feature tokens.

    Each entry of ``token_keys`` (a ``[..., E_i]`` vector, or a ``[..., N_i, E_i]`` sequence for
    the keys in ``sequence_keys``) is projected to ``d_model`` and gets a learned token-type
    embedding (shared by the tokens of one sequence); a pre-norm transformer encoder
    (``num_encoder_layers``) runs over these tokens; a decoder (``num_decoder_layers``) with ``chunk_size`` learned queries
    cross-attends to them; a linear head gives one action per query. The chunk is written to
    ``chunk_key`` and its first step to ``action_key`` (what is executed; see
    :class:`TemporalEnsemble` for ACT's averaging over overlapping chunks).

    A sequence may come with a validity mask (``mask_keys``: ``[..., N_i]`` bool, ``False``
    tokens are never attended to) and with 3D positions (``position_keys``: ``[..., N_i, 3]``).
    With positions the encoder is a :class:`~sbp_rl.modules.points.rope3d.RoPETransformerEncoder`
    (the same layers plus 3D RoPE on queries and keys; tokens without positions are not
    rotated), otherwise PyTorch's ``nn.TransformerEncoder``.

    Args:
        token_dims (Sequence[int]): last-dimension size of each ``token_keys`` entry.
        action_dim (int): action size ``A``.

    Keyword Args:
        token_keys (Sequence[NestedKey]): the token inputs. Defaults to
            ``("image_features", "proprio", "task_embedding", "map_token")``.
        chunk_size (int): predicted steps ``H``. Defaults to ``16``.
        d_model (int): transformer width. Defaults to ``256``.
        num_heads (int): attention heads. Defaults to ``8``.
        num_encoder_layers (int): encoder layers. Defaults to ``4``.
        num_decoder_layers (int): decoder layers. Defaults to ``6``.
        dim_feedforward (int): feed-forward width. Defaults to ``1024``.
        dropout (float): dropout. Defaults to ``0.1``.
        sequence_keys (Sequence[NestedKey]): the ``token_keys`` whose entries are token
            sequences ``[..., N, E]``. Defaults to none.
        mask_keys (Mapping[NestedKey, NestedKey], optional): sequence key -> key of its
            ``[..., N]`` bool validity mask. Defaults to none (all valid).
        position_keys (Mapping[NestedKey, NestedKey], optional): sequence key -> key of its
            ``[..., N, 3]`` positions (metres), enabling 3D RoPE; ``d_model / num_heads`` must
            then be a multiple of 6. Defaults to none.
        rope_wavelengths (tuple[float, float]): shortest and longest RoPE wavelength. Defaults
            to ``(0.02, 4.0)``.
        chunk_key (NestedKey): where the chunk goes. Defaults to ``"action_chunk"``.
        action_key (NestedKey): where the first action goes. Defaults to ``"action"``.
        device (torch.device, optional): device of the parameters. Defaults to ``None``.
        dtype (torch.dtype, optional): dtype of the parameters. Defaults to ``None``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> policy = ACTPolicy([6, 3], 2, token_keys=["image_features", "proprio"], chunk_size=4,
        ...                    d_model=16, num_heads=2, num_encoder_layers=1, num_decoder_layers=1,
        ...                    dim_feedforward=32)
        >>> td = policy(TensorDict({"image_features": torch.randn(5, 6), "proprio": torch.randn(5, 3)}, [5]))
        >>> td["action_chunk"].shape, td["action"].shape
        (torch.Size([5, 4, 2]), torch.Size([5, 2]))

        Patch tokens with 3D positions (RoPE) next to a vector token:

        >>> policy = ACTPolicy([6, 3], 2, token_keys=["patches", "proprio"], chunk_size=4,
        ...                    sequence_keys=["patches"], position_keys={"patches": "xyz"},
        ...                    mask_keys={"patches": "valid"}, d_model=24, num_heads=2,
        ...                    num_encoder_layers=1, num_decoder_layers=1, dim_feedforward=32)
        >>> td = TensorDict({"patches": torch.randn(5, 9, 6), "xyz": torch.randn(5, 9, 3),
        ...                  "valid": torch.rand(5, 9) > 0.3, "proprio": torch.randn(5, 3)}, [5])
        >>> policy(td)["action_chunk"].shape
        torch.Size([5, 4, 2])
    """

    def __init__(
        self,
        token_dims: Sequence[int],
        action_dim: int,
        *,
        token_keys: Sequence[NestedKey] = (IMAGE_FEATURES, PROPRIO, TASK_EMBEDDING, MAP_TOKEN),
        chunk_size: int = 16,
        d_model: int = 256,
        num_heads: int = 8,
        num_encoder_layers: int = 4,
        num_decoder_layers: int = 6,
        dim_feedforward: int = 1024,
        dropout: float = 0.1,
        sequence_keys: Sequence[NestedKey] = (),
        mask_keys: Mapping[NestedKey, NestedKey] | None = None,
        position_keys: Mapping[NestedKey, NestedKey] | None = None,
        rope_wavelengths: tuple[float, float] = (0.02, 4.0),
        chunk_key: NestedKey = "action_chunk",
        action_key: NestedKey = "action",
        device: torch.device | str | None = None,
        dtype: torch.dtype | None = None,
    ) -> None:
        super().__init__()
        token_keys, token_dims = list(token_keys), [int(d) for d in token_dims]
        if not token_keys or len(token_keys) != len(token_dims):
            raise ValueError(
                f"token_dims must give one size per token key: {len(token_keys)} keys "
                f"{token_keys}, {len(token_dims)} sizes {token_dims}."
            )
        if chunk_size < 1 or action_dim < 1:
            raise ValueError(
                f"chunk_size and action_dim must be >= 1, got {chunk_size} and {action_dim}."
            )
        sequence_keys = list(sequence_keys)
        mask_keys, position_keys = dict(mask_keys or {}), dict(position_keys or {})
        for name, keys in (("sequence_keys", sequence_keys), ("mask_keys", mask_keys)):
            stray = [k for k in keys if k not in token_keys]
            if stray:
                raise ValueError(f"{name} {stray} are not token keys {token_keys}.")
        stray = [k for k in list(mask_keys) + list(position_keys) if k not in sequence_keys]
        if stray:
            raise ValueError(
                f"mask_keys / position_keys {stray} must be sequence_keys {sequence_keys}."
            )
        if position_keys and (d_model % num_heads or (d_model // num_heads) % 6):
            raise ValueError(
                f"position_keys (3D RoPE) need d_model / num_heads to be a multiple of 6, got "
                f"d_model={d_model}, num_heads={num_heads}."
            )
        factory = {"device": device, "dtype": dtype}
        self.token_keys = token_keys
        self.token_dims = token_dims
        self.sequence_keys = sequence_keys
        self.mask_keys = mask_keys
        self.position_keys = position_keys
        self.action_dim = action_dim
        self.chunk_size = chunk_size
        extra = [*mask_keys.values(), *position_keys.values()]
        self.in_keys = list(dict.fromkeys([*token_keys, *extra]))
        self.out_keys = [chunk_key, action_key]
        self.token_proj = nn.ModuleList(nn.Linear(d, d_model, **factory) for d in token_dims)
        self.token_type = nn.Parameter(torch.randn(len(token_dims), d_model, **factory) * 0.02)
        self.queries = nn.Parameter(torch.randn(chunk_size, d_model, **factory) * 0.02)
        layer_kwargs = {
            "d_model": d_model,
            "nhead": num_heads,
            "dim_feedforward": dim_feedforward,
            "dropout": dropout,
            "batch_first": True,
            "norm_first": True,
            **factory,
        }
        if position_keys:
            self.encoder = RoPETransformerEncoder(
                num_encoder_layers,
                d_model,
                num_heads,
                dim_feedforward,
                dropout,
                *rope_wavelengths,
                **factory,
            )
        else:
            self.encoder = nn.TransformerEncoder(
                nn.TransformerEncoderLayer(**layer_kwargs),
                num_encoder_layers,
                norm=nn.LayerNorm(d_model, **factory),
                enable_nested_tensor=False,
            )
        self.decoder = nn.TransformerDecoder(
            nn.TransformerDecoderLayer(**layer_kwargs),
            num_decoder_layers,
            norm=nn.LayerNorm(d_model, **factory),
        )
        self.head = nn.Linear(d_model, action_dim, **factory)

    def predict(
        self,
        *tokens: torch.Tensor,
        masks: Mapping[NestedKey, torch.Tensor] | None = None,
        positions: Mapping[NestedKey, torch.Tensor] | None = None,
    ) -> torch.Tensor:
        """The chunk ``[..., H, A]`` from the token inputs (in ``token_keys`` order).

        Args:
            *tokens (torch.Tensor): ``[..., E_i]`` vectors, ``[..., N_i, E_i]`` for sequences.

        Keyword Args:
            masks (Mapping[NestedKey, torch.Tensor], optional): ``[..., N_i]`` bool masks, by
                token key (the keys of ``mask_keys``). Defaults to none.
            positions (Mapping[NestedKey, torch.Tensor], optional): ``[..., N_i, 3]`` positions,
                by token key (the keys of ``position_keys``; all of them are needed).
        """
        if len(tokens) != len(self.token_keys):
            raise ValueError(
                f"ACTPolicy expected {len(self.token_keys)} tokens, got {len(tokens)}."
            )
        masks, positions = dict(masks or {}), dict(positions or {})
        missing = [k for k in self.position_keys if k not in positions]
        if missing:
            raise ValueError(f"ACTPolicy: positions of {missing} are needed (3D RoPE).")
        lead = None
        parts, pads, coords, rotate = [], [], [], []
        for i, (key, dim, value) in enumerate(
            zip(self.token_keys, self.token_dims, tokens, strict=True)
        ):
            is_seq = key in self.sequence_keys
            if value.shape[-1] != dim or (is_seq and value.ndim < 2):
                shape = "[..., N, E]" if is_seq else "[..., E]"
                raise ValueError(
                    f"ACTPolicy: {key!r} must have last dimension {dim} ({shape}), got "
                    f"{list(value.shape)}."
                )
            this_lead = value.shape[:-2] if is_seq else value.shape[:-1]
            if lead is None:
                lead = this_lead
            elif this_lead != lead:
                raise ValueError(
                    f"ACTPolicy: {key!r} has leading dimensions {list(this_lead)}, the first "
                    f"token {list(lead)}."
                )
            seq = value.reshape(-1, value.shape[-2] if is_seq else 1, dim)
            batch, count = seq.shape[:2]
            parts.append(self.token_proj[i](seq) + self.token_type[i])
            pad = torch.zeros(batch, count, dtype=torch.bool, device=seq.device)
            if key in masks:
                mask = masks[key]
                if mask.dtype != torch.bool or mask.shape != value.shape[:-1]:
                    raise ValueError(
                        f"ACTPolicy: the mask of {key!r} must be bool {list(value.shape[:-1])}, "
                        f"got {mask.dtype} {list(mask.shape)}."
                    )
                pad = ~mask.reshape(batch, count)
            pads.append(pad)
            if self.position_keys:
                xyz = torch.zeros(batch, count, 3, dtype=seq.dtype, device=seq.device)
                if key in self.position_keys:
                    pos = positions[key]
                    if pos.shape != (*value.shape[:-1], 3):
                        raise ValueError(
                            f"ACTPolicy: the positions of {key!r} must be "
                            f"{[*value.shape[:-1], 3]}, got {list(pos.shape)}."
                        )
                    xyz = pos.reshape(batch, count, 3).to(seq.dtype)
                coords.append(xyz)
                rotate.append(torch.full_like(pad, key in self.position_keys))
        x = torch.cat(parts, dim=1)  # [N, T, d_model]
        padding = None  # no masked token: no mask (and no device sync to find that out)
        if masks:
            pad = torch.cat(pads, dim=1)
            # A fully padded sequence must not leave a row with nothing to attend to: vector tokens
            # are never padded, so only a policy made of sequences alone needs this guard.
            padding = pad & ~pad.all(-1, keepdim=True)
        if self.position_keys:
            xyz = torch.cat(coords, dim=1)
            memory = self.encoder(x, xyz, torch.cat(rotate, dim=1), padding)
        else:
            memory = self.encoder(x, src_key_padding_mask=padding)
        queries = self.queries.expand(x.shape[0], -1, -1)
        chunk = self.head(self.decoder(queries, memory, memory_key_padding_mask=padding))
        return chunk.reshape(*lead, self.chunk_size, self.action_dim)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Write the chunk and its first action."""
        chunk = self.predict(
            *(tensordict.get(key) for key in self.token_keys),
            masks={k: tensordict.get(m) for k, m in self.mask_keys.items()},
            positions={k: tensordict.get(p) for k, p in self.position_keys.items()},
        )
        tensordict.set(self.out_keys[0], chunk)
        tensordict.set(self.out_keys[1], chunk[..., 0, :])
        return tensordict


class TemporalEnsemble(nn.Module):
    """ACT's temporal ensembling: average the actions that overlapping chunks predict for now.

    At each step the chunk predicted now is added to running sums over the next ``H`` steps;
    the executed action averages every prediction made for the current step with weights
    ``exp(-m * i)``, ``i = 0`` for the oldest one (Zhao et al. 2023, sec. IV-B). The state is two
    buffers sized on first use; rows are cleared by :meth:`reset` or by passing ``is_init``
    (TorchRL's :class:`~torchrl.envs.transforms.InitTracker` key) to :meth:`forward`.

    Args:
        m (float): ensembling temperature; ``0`` is a plain average. Defaults to ``0.01``.

    Examples:
        >>> import torch
        >>> ens = TemporalEnsemble(m=0.0)
        >>> ens(torch.tensor([[[1.0], [3.0]]])).tolist()  # only one chunk so far
        [[1.0]]
        >>> ens(torch.tensor([[[5.0], [7.0]]])).tolist()  # mean of 3 (old) and 5 (new)
        [[4.0]]
    """

    def __init__(self, m: float = 0.01) -> None:
        super().__init__()
        self.m = float(m)
        self.register_buffer("_sums", torch.zeros(0), persistent=False)
        self.register_buffer("_weights", torch.zeros(0), persistent=False)

    def reset(self, mask: torch.Tensor | None = None) -> None:
        """Forget the past chunks of the rows where ``mask`` is ``True`` (all rows if ``None``)."""
        if mask is None:
            self._sums.zero_()
            self._weights.zero_()
        elif self._sums.numel():
            mask = mask.reshape(self._weights.shape[0], -1).any(-1)
            self._sums[mask] = 0.0
            self._weights[mask] = 0.0

    def forward(self, chunk: torch.Tensor, is_init: torch.Tensor | None = None) -> torch.Tensor:
        """The action ``[B, A]`` to execute, given the chunk ``[B, H, A]`` predicted now."""
        if chunk.ndim != 3:
            raise ValueError(
                f"TemporalEnsemble expected a chunk [B, H, A], got {list(chunk.shape)}."
            )
        if self._sums.shape != chunk.shape or self._sums.dtype != chunk.dtype:
            self._sums = torch.zeros_like(chunk)
            self._weights = torch.zeros(chunk.shape[:2], device=chunk.device, dtype=chunk.dtype)
        if is_init is not None:
            self.reset(is_init)
        # Older predictions gain weight exp(m) per step relative to the newest one.
        age = math.exp(self.m)
        sums = self._sums * age + chunk.detach()
        weights = self._weights * age + 1.0
        action = sums[:, 0] / weights[:, :1]
        self._sums = torch.cat([sums[:, 1:], torch.zeros_like(sums[:, :1])], dim=1)
        self._weights = torch.cat([weights[:, 1:], torch.zeros_like(weights[:, :1])], dim=1)
        return action
