"""Large CPU tables backed by transparent huge pages (:func:`empty_table`)."""

from __future__ import annotations

import ctypes
import logging
import sys

import torch
from torch import Tensor

__all__ = ["empty_table"]

_log = logging.getLogger(__name__)

_MADV_HUGEPAGE = 14  # Linux
_HUGE_PAGE = 2**21
_HUGE_PAGE_MIN_BYTES = 2**25


def empty_table(
    *shape: int, dtype: torch.dtype, device: torch.device | str | None = None
) -> Tensor:
    """An uninitialised tensor; on Linux CPU, large ones are backed by transparent huge pages.

    Rows of a hashed table are read and written at random, so with 4 KiB pages nearly every row
    access misses the TLB; asking for 2 MiB pages (``madvise(MADV_HUGEPAGE)``, before the memory
    is first touched) made the forward of a 1 GiB table ~3x faster on a 2-core VM. Tensors under
    32 MiB, other devices and other systems get a plain ``torch.empty``; the advice is a hint and
    failures are ignored.

    Examples:
        >>> empty_table(4, 3, dtype=torch.float32).shape
        torch.Size([4, 3])
    """
    out = torch.empty(shape, dtype=dtype, device=device)
    nbytes = out.numel() * out.element_size()
    if (
        out.device.type == "cpu"
        and sys.platform.startswith("linux")
        and nbytes >= _HUGE_PAGE_MIN_BYTES
    ):
        start = -(-out.data_ptr() // _HUGE_PAGE) * _HUGE_PAGE  # whole huge pages inside `out`
        end = (out.data_ptr() + nbytes) // _HUGE_PAGE * _HUGE_PAGE
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            if end > start and libc.madvise(
                ctypes.c_void_p(start), ctypes.c_size_t(end - start), _MADV_HUGEPAGE
            ):
                _log.debug("madvise(MADV_HUGEPAGE) failed, errno %d", ctypes.get_errno())
        except (OSError, AttributeError) as err:  # no libc / no madvise
            _log.debug("no transparent huge pages: %s", err)
    return out
