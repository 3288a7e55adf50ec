"""Shared test setup: a persistent compilation cache, a repo-local airway cache, the
small test anatomy, and how xdist hands the files to its workers.

Both caches can be pointed elsewhere (JAX_COMPILATION_CACHE_DIR, JAXBRONCHO_CACHE), e.g.
at empty folders to time the suite as a fresh clone runs it.
"""

import fcntl
import os
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
os.environ.setdefault("JAXBRONCHO_CACHE", str(ROOT / ".cache" / "jaxbroncho"))

# isort: off
import jaxbroncho  # noqa: E402,F401  before jax: hoisted constants (jaxbroncho/__init__.py)
import jax  # noqa: E402
# isort: on

jax.config.update("jax_compilation_cache_dir",
                  os.environ.get("JAX_COMPILATION_CACHE_DIR") or str(ROOT / ".cache" / "jax"))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)

# JAXBRONCHO_COMPILE_LOG=FILE: append one tab-separated line per XLA compilation (the
# test, the jitted function, the seconds, persistent-cache hits included as short ones)
# and one per finished test (the test, "<end>", the wall clock) to FILE.<worker>, to
# see where a fresh clone's suite spends its compile time and when each worker idles.
_LOG = None
if os.environ.get("JAXBRONCHO_COMPILE_LOG"):
    from jax import monitoring

    _LOG = open(f"{os.environ['JAXBRONCHO_COMPILE_LOG']}."
                f"{os.environ.get('PYTEST_XDIST_WORKER', 'main')}", "a", buffering=1)

    def _record(event, seconds, fun_name="?", **_):
        if event == "/jax/core/compile/backend_compile_duration":
            test = os.environ.get("PYTEST_CURRENT_TEST", "-").rsplit(" ", 1)[0]
            _LOG.write(f"{test}\t{fun_name}\t{seconds:.2f}\n")

    monitoring.register_event_duration_secs_listener(_record)


def pytest_runtest_logfinish(nodeid, location):
    if _LOG is not None:
        _LOG.write(f"{nodeid}\t<end>\t{time.time():.1f}\n")

# A small anatomy that bakes in seconds: generations 0-4 at the default fine
# spacing (0.25 mm) with a 2 mm band.
SMALL = dict(max_generation=4, grid_band=2e-3, cloud_points=3000)


@pytest.fixture(scope="session")
def small_airway():
    """The small test anatomy (tests/airways, tests/env, tests/agents), baked once per
    machine: the bake is under a file lock, so on a fresh clone one xdist worker bakes it
    and the other loads it from the airway cache instead of baking it too."""
    from jaxbroncho.airways import build_airway, get_case
    from jaxbroncho.airways.airway import cache_dir

    cache_dir().mkdir(parents=True, exist_ok=True)
    with open(cache_dir() / "test-small.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        return build_airway(get_case("default").replace(name="test-small", **SMALL),
                            progress=False)


@pytest.fixture()
def script():
    """``script(name)``: the module ``scripts/<name>.py``, loaded from its file (scripts/
    is not a package)."""
    import importlib.util

    def load(name: str):
        spec = importlib.util.spec_from_file_location(name, ROOT / "scripts" / f"{name}.py")
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        return mod

    return load


# Work units for ``--dist loadgroup`` (scripts/test.sh): one per file, as with
# loadfile, except that the files in a group below run on one worker, where they
# share compiled programs (tests/env/conftest.py's ``jitted`` reset and step: about
# 2.5 minutes on a loaded core, compiled once instead of on both workers at once;
# the physics files' jit(step) of the tiny robot in the straight tube). Units go
# out heaviest first (--no-loadscope-reorder keeps this order), so no long file
# starts last while the other worker idles; keep the list in the order of a fresh
# clone's wall times (summed per unit; JAXBRONCHO_COMPILE_LOG's per-test end
# times at 398ce58 on an AMD EPYC, less the physics compiles 9308abb shares).
GROUPS = {
    "tests/env/test_env.py": "env-session",
    "tests/env/test_explorer.py": "env-session",
    "tests/env/test_aea.py": "env-session",
    "tests/physics/test_physics.py": "physics",
    "tests/physics/test_chain_solve.py": "physics",
    # The agent files that train the tiny run share it and its pretraining
    # (tests/agents/conftest.py: about 2 minutes, built once instead of twice).
    "tests/agents/test_train.py": "agents-run",
    "tests/agents/test_bc.py": "agents-run",
    # The notebooks compile the analysis tests' sensitivity and identify_moduli
    # programs and the planner tests' batched reset and receding horizon (notebook
    # 02's small mode is their env and settings): after them, on one worker, they
    # load these from the persistent cache.
    "tests/analysis/test_analysis.py": "analysis",
    "tests/analysis/test_planner.py": "analysis",
    "tests/test_notebooks.py": "analysis",
    # The viewer's files share one jitted session and one viser server.
    "tests/viewer/test_session.py": "viewer-session",
    "tests/viewer/test_server.py": "viewer-session",
    "tests/viewer/test_browser.py": "viewer-session",
}
HEAVIEST_FIRST = [
    "analysis",
    "agents-run",
    "env-session",
    "physics",
    "tests/env/test_rollout.py",
    "tests/agents/test_agent_networks.py",
    "viewer-session",
    "tests/agents/test_ppo_learns.py",
    "tests/env/test_wrappers.py",
    "tests/analysis/test_localise.py",
    "tests/agents/test_ppo.py",
    "tests/render/test_render.py",
]


def pytest_collection_modifyitems(config, items):
    for item in items:
        path = item.nodeid.split("::")[0]
        item.add_marker(pytest.mark.xdist_group(GROUPS.get(path, path)))

    def rank(item):
        path = item.nodeid.split("::")[0]
        unit = GROUPS.get(path, path)
        return HEAVIEST_FIRST.index(unit) if unit in HEAVIEST_FIRST else len(HEAVIEST_FIRST)

    items.sort(key=rank)  # stable: a file's own tests keep their order
