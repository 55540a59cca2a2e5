"""python-can's MF4 module with asammdf loaded, also in a rig program that started without it.

The rig's own programs start with asammdf kept out of ``import can`` (see :mod:`rig`): it costs
about 0.6 s of CPU a process, and nodes, brokers and most commands never touch an .mf4. Code that
reads or writes one asks for the module here first: asammdf is let in and python-can's
``can.io.mf4`` is executed again in place, so its reader and writer (also as python-can's
``can.Logger`` and ``can.LogReader`` hold them) find asammdf from then on.
"""

from __future__ import annotations

import importlib
import sys
from types import ModuleType


def mf4_module() -> ModuleType:
    """``can.io.mf4``, with asammdf imported when it is installed."""
    import can.io.mf4 as mf4

    if "asammdf" in sys.modules and sys.modules["asammdf"] is None:
        del sys.modules["asammdf"]
        importlib.reload(mf4)
    return mf4


def mf4_ready(path) -> None:
    """Before a python-can writer or reader is made for ``path``: load MF4 support if it is an .mf4."""
    if str(path).lower().endswith(".mf4"):
        mf4_module()


__all__ = ["mf4_module", "mf4_ready"]
