"""vce-hil-rig: a software hardware-in-the-loop rig for distributed engine control over CAN."""

import os as _os
import sys as _sys

__version__ = "0.1.0"


def _own_process() -> bool:
    """Whether this interpreter runs one of the rig's own programs: ``python -m rig...`` (the
    nodes, brokers, supervisor and their helpers) or the ``rig`` command."""
    argv = getattr(_sys, "orig_argv", None) or _sys.argv
    if "-m" in argv[:-1]:
        return argv[argv.index("-m") + 1].startswith("rig.")
    return _os.path.basename(_sys.argv[0] or "") == "rig"


# python-can loads its MF4 support at ``import can``: asammdf, and pandas with it, about 0.6 s of
# CPU in every process that imports can (measured: `import rig.runtime.entry` 0.91 s of CPU,
# 0.33 s without). The rig's own programs keep asammdf out until they read or write an .mf4
# (:func:`rig.recorder.mf4support.mf4_module` lets it in then). A program of the user's that
# imports rig is left alone. RIG_MF4_EAGER=1 turns this off.
if _own_process() and "asammdf" not in _sys.modules and _os.environ.get("RIG_MF4_EAGER") != "1":
    _sys.modules["asammdf"] = None  # `import asammdf` now raises ImportError, which python-can expects
