"""Every notebook in notebooks/ runs top to bottom in small mode and ends in a figure.

Each ``notebooks/*.ipynb`` (picked up by the glob, so new notebooks are tested too) is
executed with nbclient in a fresh ``python3`` kernel started from this interpreter, with
``JAXBRONCHO_SMALL=1`` (the tiny robot and few steps) and the repository root as the
working directory. The kernelspec is written for ``sys.executable`` into a temporary
prefix put first on ``JUPYTER_PATH``, so a ``python3`` kernel installed elsewhere (a user's
``~/.local/share/jupyter``) cannot run the notebooks with another Python. The kernel
shares the tests' persistent compilation cache (``JAX_COMPILATION_CACHE_DIR``, default
``.cache/jax``).
"""

import os
import sys
import time
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")
kernelspec = pytest.importorskip("ipykernel.kernelspec")

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.ipynb"))
CELL_TIMEOUT = 300  # s, per cell


@pytest.fixture(scope="module")
def jupyter_path(tmp_path_factory):
    """A data directory holding a ``python3`` kernelspec that runs ``sys.executable``."""
    prefix = tmp_path_factory.mktemp("jupyter")
    kernelspec.install(kernel_name="python3", prefix=str(prefix))
    return prefix / "share" / "jupyter"


@pytest.mark.timeout(900)
@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_notebook_runs_and_ends_in_a_figure(path, jupyter_path, monkeypatch):
    from jupyter_client.kernelspec import KernelSpecManager

    monkeypatch.setenv("JUPYTER_PATH", str(jupyter_path))
    assert KernelSpecManager().get_kernel_spec("python3").argv[0] == sys.executable
    env = dict(os.environ, JAXBRONCHO_SMALL="1",
               MPLBACKEND="module://matplotlib_inline.backend_inline",
               JAX_COMPILATION_CACHE_DIR=os.environ.get("JAX_COMPILATION_CACHE_DIR")
               or str(ROOT / ".cache" / "jax"))
    nb = nbformat.read(path, as_version=4)
    client = nbclient.NotebookClient(nb, kernel_name="python3", timeout=CELL_TIMEOUT,
                                     resources={"metadata": {"path": str(ROOT)}})
    t0 = time.time()
    client.execute(env=env)  # raises CellExecutionError on the first failing cell
    print(f"{path.name}: {time.time() - t0:.1f} s")

    code = [c for c in nb.cells if c.cell_type == "code"]
    assert code, f"{path.name} has no code cell"
    errors = [o for c in code for o in c.outputs if o.output_type == "error"]
    assert not errors, errors
    last = code[-1].outputs
    assert any("image/png" in o.get("data", {}) for o in last), \
        f"the last code cell of {path.name} shows no figure"
    text = "".join(o.get("text", "") for o in last if o.output_type == "stream"
                   and o.get("name") == "stdout")
    assert text.strip(), f"the last code cell of {path.name} prints nothing"
