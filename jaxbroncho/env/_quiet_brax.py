"""Import Brax without the optional-backend notice it prints on stdout.

``mujoco.mjx`` (which Brax imports) calls ``print('Failed to import warp:',
e)`` and ``print('Failed to import mujoco_warp:', e)`` when the optional
NVIDIA Warp backend is absent, as it is here: we never use it. Being a
``print``, no logging or warnings filter reaches it, and on stdout it would
corrupt ``--json`` output. So the first import of Brax runs with stdout
captured, and every captured line except exactly those two notices is
written on. The ``jaxbroncho.env`` package imports this module before
anything that imports Brax.
"""

from __future__ import annotations

import contextlib
import io
import re
import sys

WARP_NOTICE = re.compile(r"Failed to import (mujoco_)?warp: ")


def import_brax_quietly() -> None:
    """Import ``brax.envs.base``, dropping only the Warp notices from stdout."""
    if "brax.envs.base" in sys.modules:
        return
    captured = io.StringIO()
    try:
        with contextlib.redirect_stdout(captured):
            import brax.envs.base  # noqa: F401
    finally:
        for line in captured.getvalue().splitlines(keepends=True):
            if not WARP_NOTICE.match(line):
                sys.stdout.write(line)


import_brax_quietly()
