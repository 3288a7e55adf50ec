"""Mesh export and the task reference paths."""

import jax
import numpy as np
import pytest
import trimesh

from jaxbroncho.airways import NAMED_TASKS, grid_distance
from jaxbroncho.airways.mesh import export_mesh


@pytest.fixture(scope="module")
def mesh(small_airway):
    return small_airway.mesh(factor=2)


def test_mesh_is_watertight_and_on_the_zero_set(small_airway, mesh):
    assert mesh.is_watertight
    assert mesh.volume > 0
    v = np.asarray(mesh.vertices[:: max(1, len(mesh.vertices) // 3000)], np.float32)
    d = jax.vmap(lambda p: grid_distance(small_airway.grid, p))(v)
    assert np.abs(np.asarray(d)).max() < 0.1e-3


@pytest.mark.parametrize("suffix", [".stl", ".obj", ".ply"])
def test_mesh_export_round_trip(mesh, tmp_path, suffix):
    path = str(tmp_path / f"tree{suffix}")
    export_mesh(mesh, path)
    back = trimesh.load(path, force="mesh")
    assert len(back.faces) == len(mesh.faces)


def test_mesh_export_rejects_unknown_format(mesh, tmp_path):
    with pytest.raises(ValueError, match="stl"):
        export_mesh(mesh, str(tmp_path / "tree.vtk"))


@pytest.mark.parametrize("name", sorted(NAMED_TASKS))
def test_named_tasks_and_paths(small_airway, name):
    tree = small_airway.tree
    lobe_name, gen, _ = NAMED_TASKS[name]
    if gen > int(np.asarray(tree.generation).max()):
        name = f"{lobe_name}:4:{NAMED_TASKS[name][2]}"  # the small tree stops at generation 4
        gen = 4
    path = small_airway.task(name)
    n = int(path.num)
    branches = np.asarray(path.branches)[:n]
    assert branches[0] == 0 and n == gen + 1
    assert np.asarray(tree.generation)[branches[-1]] == gen
    from jaxbroncho.airways import LOBE_NAMES

    assert LOBE_NAMES[int(np.asarray(tree.lobe)[branches[-1]])] == lobe_name
    starts, ends = np.asarray(path.starts), np.asarray(path.ends)
    np.testing.assert_allclose(starts[1:n], ends[: n - 1], atol=1e-6)  # contiguous
    np.testing.assert_allclose(np.asarray(path.target), ends[n - 1])
    line = np.asarray(path.centerline)
    assert float(path.length) == pytest.approx(
        np.linalg.norm(np.diff(line, axis=0), axis=1).sum(), rel=1e-5
    )
    np.testing.assert_allclose(line[0], np.asarray(small_airway.entry), atol=1e-7)
    # Deterministic: the same tree gives the same task.
    again = small_airway.task(name)
    np.testing.assert_array_equal(np.asarray(again.branches), np.asarray(path.branches))
