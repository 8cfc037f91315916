"""Progress reporting that stays tidy both in a terminal and in a saved notebook.

In a terminal the bar refreshes every 0.5 s. Inside a notebook kernel (which is
how papermill runs us) the bar is plain text refreshed at most every 30 s, so
an executed notebook keeps a handful of lines instead of thousands, and no
widget is saved frozen at 0 %.
"""
from __future__ import annotations

import sys

from tqdm import tqdm as _tqdm

__all__ = ["progress"]


def _in_kernel() -> bool:
    return "ipykernel" in sys.modules


def progress(iterable=None, total=None, desc: str | None = None, disable: bool = False):
    """Wrap ``iterable`` in a tidy progress bar (see module docstring)."""
    kernel = _in_kernel()
    return _tqdm(iterable, total=total, desc=desc, disable=disable, mininterval=30.0 if kernel else 0.5,
                 ncols=80, ascii=kernel, file=sys.stdout if kernel else sys.stderr, leave=True)
