"""Importing the env must not print mujoco.mjx's optional-Warp notice."""

import importlib.util
import subprocess
import sys

import pytest

NOTICE = "Failed to import"


def _run(code):
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=300, check=True)
    return done.stdout + done.stderr


@pytest.mark.skipif(importlib.util.find_spec("warp") is not None,
                    reason="with Warp installed mujoco.mjx prints no notice")
def test_env_import_drops_only_the_warp_notice():
    # Brax alone prints it (else this test would prove nothing) ...
    assert NOTICE in _run("import brax.envs.base")
    # ... jaxbroncho.env does not, and the process's own stdout still comes through.
    out = _run("import jaxbroncho.env; print('after')")
    assert NOTICE not in out
    assert out.strip().endswith("after")
