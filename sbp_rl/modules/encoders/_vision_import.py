"""Importing packages that pull in torchvision, when torchvision's C++ operators do not load."""

from __future__ import annotations

import importlib
import sys
import warnings
from types import ModuleType

import torch

__all__ = ["import_module"]

_TORCHVISION_FAKE_OPS = ("nms", "qnms")


def _allow_torchvision_without_ops() -> None:
    # torchvision 0.28's PyPI wheel is built against CUDA torch; beside a CPU torch its C++ ops
    # do not load, and its import then dies registering fake kernels for torchvision::nms and
    # torchvision::qnms ("operator torchvision::nms does not exist"). Declaring those two schemas
    # lets it import without ops: its Python transforms (all that timm, open_clip and
    # transformers use here) work, and calling an op still raises torchvision's own
    # "Couldn't load custom C++ ops" error.
    for op in _TORCHVISION_FAKE_OPS:
        try:
            torch.library.define(
                f"torchvision::{op}", "(Tensor dets, Tensor scores, float iou_threshold) -> Tensor"
            )
        except RuntimeError:  # already declared
            pass
    for name in [m for m in sys.modules if m == "torchvision" or m.startswith("torchvision.")]:
        del sys.modules[name]
    warnings.warn(
        "torchvision's C++ operators do not load beside this torch build (for example a CUDA "
        "torchvision wheel next to a CPU torch); importing torchvision without them: its "
        "transforms work, its ops (nms, roi_align, ...) raise. Install the torchvision build "
        "that matches torch to silence this.",
        RuntimeWarning,
        stacklevel=3,
    )


def import_module(name: str) -> ModuleType:
    """``importlib.import_module(name)``, retried once without torchvision's C++ operators.

    When importing ``name`` fails because an installed torchvision cannot register its operators
    (``RuntimeError: operator torchvision::nms does not exist``, possibly re-raised as an
    ``ImportError`` by a lazy importer such as transformers'), the two operator schemas it
    needs are declared, a warning is issued, and the import is retried. Any other error,
    including ``ImportError`` for a missing package, propagates unchanged.

    Args:
        name (str): the module to import, e.g. ``"timm"``.

    Returns:
        ModuleType: the module.

    Examples:
        >>> import_module("json").dumps([1])
        '[1]'
    """
    try:
        return importlib.import_module(name)
    except (RuntimeError, ImportError) as e:
        if not _caused_by_torchvision_ops(e):
            raise
    _allow_torchvision_without_ops()
    return importlib.import_module(name)


def _caused_by_torchvision_ops(error: BaseException) -> bool:
    # transformers' lazy modules re-raise the RuntimeError as an ImportError: walk the chain.
    seen = set()
    while error is not None and id(error) not in seen:
        seen.add(id(error))
        if isinstance(error, RuntimeError) and "operator torchvision::" in str(error):
            return True
        error = error.__cause__ or error.__context__
    return False
