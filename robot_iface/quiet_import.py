"""pybullet's C module prints ``pybullet build time: ...`` on stderr when it is imported;
that line is noise on a user's terminal and in the daemons' logs.  The only import of
pybullet in the package goes through here."""

from __future__ import annotations

import importlib
import os
import sys
from types import ModuleType


def import_quietly(name: str = "pybullet") -> ModuleType:
    """Import ``name`` with file descriptors 1 and 2 sent to /dev/null meanwhile."""
    if name in sys.modules:
        return sys.modules[name]
    for f in (sys.stdout, sys.stderr):
        f.flush()
    saved = [os.dup(1), os.dup(2)]
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 1)
            os.dup2(null.fileno(), 2)
            return importlib.import_module(name)
    finally:
        for fd, s in zip((1, 2), saved, strict=True):
            os.dup2(s, fd)
            os.close(s)
