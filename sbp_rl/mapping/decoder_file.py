"""Versioned files of a pre-trained :class:`~sbp_rl.modules.latent_map.decoder.LatentDecoder`.

A decoder only makes sense with the latents it was trained on (the grid's levels and features) and
the embedding space it decodes into (the patch encoder), so the file records both next to the
weights. It is a plain ``torch.save`` dict, read back with ``weights_only=True`` and written
atomically::

    {"format": "sbp-rl/latent-decoder", "version": 1,
     "architecture": {"in_dim": d, "out_dim": k, "hidden_dim": h, "num_layers": n},
     "state_dict": {...}, "fingerprint": str, "encoder_name": str,
     "grid": {"resolutions": [...], "features_per_level": c, ...}}
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from sbp_rl._io import atomic_torch_save, load_versioned
from sbp_rl.modules.latent_map.decoder import LatentDecoder
from sbp_rl.modules.latent_map.grid_config import GridConfig, same_values

__all__ = ["DecoderFileError", "DecoderMismatchError", "load_decoder", "save_decoder"]

FORMAT = "sbp-rl/latent-decoder"
FORMAT_VERSION = 1
_ARCH_FIELDS = ("in_dim", "out_dim", "hidden_dim", "num_layers")
EXPECT_FIELDS = (*_ARCH_FIELDS, "encoder_name", "fingerprint", "resolutions", "features_per_level")


class DecoderFileError(RuntimeError):
    """A decoder file cannot be used: unreadable, corrupt or of an unsupported version."""


class DecoderMismatchError(DecoderFileError):
    """A decoder file is valid but does not match what it is loaded for.

    Attributes:
        differences (dict[str, tuple[Any, Any]]): ``{field: (expected, found)}``.
    """

    def __init__(self, path: str | os.PathLike, differences: dict[str, tuple[Any, Any]]) -> None:
        self.differences = differences
        detail = "; ".join(f"{k}: expected {a!r}, found {b!r}" for k, (a, b) in differences.items())
        super().__init__(f"decoder file {os.fspath(path)!r} does not match: {detail}")


def save_decoder(
    path: str | os.PathLike,
    decoder: LatentDecoder,
    *,
    encoder_name: str,
    grid_config: GridConfig | None = None,
) -> str:
    """Write ``decoder`` (weights, architecture, encoder and grid it belongs to) to ``path``.

    Args:
        path (str | os.PathLike): the file (replaced atomically if it exists).
        decoder (LatentDecoder): the decoder.

    Keyword Args:
        encoder_name (str): the patch encoder whose embeddings it decodes into.
        grid_config (GridConfig, optional): the grid whose latents it decodes. Defaults to
            ``None``.

    Returns:
        str: the decoder's fingerprint (what map files fitted with it record).

    Examples:
        >>> import tempfile
        >>> decoder = LatentDecoder(8, 16, hidden_dim=4)
        >>> with tempfile.TemporaryDirectory() as d:
        ...     fp = save_decoder(f"{d}/decoder.pt", decoder, encoder_name="oracle")
        ...     again = load_decoder(f"{d}/decoder.pt", expect={"in_dim": 8, "encoder_name": "oracle"})
        >>> again.fingerprint() == fp == decoder.fingerprint()
        True
    """
    if not isinstance(decoder, LatentDecoder):
        raise TypeError(f"decoder must be a LatentDecoder, got {type(decoder).__name__}")
    if not isinstance(encoder_name, str) or not encoder_name:
        raise ValueError(f"encoder_name must be a non-empty string, got {encoder_name!r}")
    bad = [k for k, v in decoder.state_dict().items() if not bool(torch.isfinite(v).all())]
    if bad:  # refused where it is made: a NaN decoder would only fail a policy much later
        raise ValueError(
            f"save_decoder: the weights {bad} hold NaN or inf (a diverged fit?); nothing was "
            f"written to {os.fspath(path)!r}"
        )
    fingerprint = decoder.fingerprint()
    payload = {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "architecture": {k: getattr(decoder, k) for k in _ARCH_FIELDS},
        "state_dict": {k: v.detach().to("cpu").clone() for k, v in decoder.state_dict().items()},
        "fingerprint": fingerprint,
        "encoder_name": encoder_name,
        "grid": None if grid_config is None else grid_config.to_dict(),
    }
    atomic_torch_save(payload, Path(path))
    return fingerprint


def load_decoder(
    path: str | os.PathLike,
    *,
    expect: Mapping[str, Any] | None = None,
    device: torch.device | str | None = None,
    dtype: torch.dtype | None = None,
) -> LatentDecoder:
    """Read a decoder file and check it against ``expect``.

    Args:
        path (str | os.PathLike): the file.

    Keyword Args:
        expect (Mapping[str, Any], optional): required values, any of ``in_dim, out_dim,
            hidden_dim, num_layers, encoder_name, fingerprint, resolutions,
            features_per_level`` (the last two compare with the recorded grid). Defaults to
            ``None``.
        device (torch.device, optional): where to put the weights. Defaults to CPU.
        dtype (torch.dtype, optional): dtype of the weights. Defaults to as saved.

    Returns:
        LatentDecoder: the decoder, weights bit-identical to the saved ones (same fingerprint
        when ``dtype`` is unchanged).

    Raises:
        FileNotFoundError: no file at ``path``.
        DecoderFileError: unreadable, corrupt, or of a newer format version.
        DecoderMismatchError: the file does not match ``expect`` (every differing field named).
    """
    path = Path(path)
    unknown = sorted(set(expect or ()) - set(EXPECT_FIELDS))
    if unknown:
        raise ValueError(f"unknown expect fields {unknown}; use some of {list(EXPECT_FIELDS)}")
    if not path.is_file():
        raise FileNotFoundError(f"no decoder file at {os.fspath(path)!r}")
    payload = load_versioned(
        path,
        file_format=FORMAT,
        max_version=FORMAT_VERSION,
        error=DecoderFileError,
        what="decoder file",
    )
    try:
        arch = {k: int(payload["architecture"][k]) for k in _ARCH_FIELDS}
        state, grid = payload["state_dict"], payload["grid"]
        found: dict[str, Any] = {
            **arch,
            "encoder_name": payload["encoder_name"],
            "fingerprint": payload["fingerprint"],
            "resolutions": None if grid is None else tuple(grid["resolutions"]),
            "features_per_level": None if grid is None else grid["features_per_level"],
        }
    except (KeyError, TypeError, ValueError) as err:
        raise DecoderFileError(
            f"decoder file {os.fspath(path)!r} has missing or invalid metadata ({type(err).__name__}: {err})"
        ) from err
    differences = {}
    for key, want in (expect or {}).items():
        want = tuple(want) if isinstance(want, list | tuple) else want
        if not same_values(want, found[key]):
            differences[key] = (want, found[key])
    if differences:
        raise DecoderMismatchError(path, differences)
    with torch.device("meta"):  # the recorded architecture's shapes, with nothing allocated
        shapes = {k: tuple(v.shape) for k, v in LatentDecoder(**arch).state_dict().items()}
    saved = {
        k: tuple(v.shape)
        for k, v in (state.items() if isinstance(state, Mapping) else ())
        if isinstance(v, torch.Tensor)
    }
    if saved != shapes:
        raise DecoderFileError(
            f"decoder file {os.fspath(path)!r}: its weights do not fit its recorded architecture "
            f"{arch} (weights {sorted(saved.items())[:4]}..., the architecture needs "
            f"{sorted(shapes.items())[:4]}...)"
        )
    decoder = LatentDecoder(**arch)
    bad = [
        k
        for k, v in (state.items() if isinstance(state, Mapping) else ())
        if isinstance(v, torch.Tensor)
        and v.is_floating_point()
        and not bool(torch.isfinite(v).all())
    ]
    if bad:
        raise DecoderFileError(
            f"decoder file {os.fspath(path)!r}: the weights {bad} hold NaN or inf"
        )
    try:
        decoder.load_state_dict(state)
    except (RuntimeError, TypeError) as err:
        raise DecoderFileError(
            f"decoder file {os.fspath(path)!r} holds unusable weights: {err}"
        ) from err
    if decoder.fingerprint() != found["fingerprint"]:
        raise DecoderFileError(
            f"decoder file {os.fspath(path)!r} is corrupt: its weights do not give the recorded fingerprint"
        )
    return decoder.to(device=device, dtype=dtype)
