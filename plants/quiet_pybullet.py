"""pybullet, imported without the line it prints when it loads ("pybullet build time: ...", on
stderr): the output of a run, a campaign or `--help` is for people. Plants import pybullet from here."""

from __future__ import annotations

import os
import sys


def _import_quietly():
    sys.stderr.flush()
    try:
        saved = os.dup(2)
    except OSError:  # no stderr to silence
        import pybullet

        return pybullet
    try:
        with open(os.devnull, "w") as devnull:
            os.dup2(devnull.fileno(), 2)
            import pybullet
    finally:
        os.dup2(saved, 2)
        os.close(saved)
    return pybullet


pybullet = _import_quietly()
