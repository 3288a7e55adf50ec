"""Importing an airway: label maps and meshes -> tree + grid, the round trip, bad input."""

import json
import warnings

import nibabel as nib
import numpy as np
import pytest
import trimesh

from jaxbroncho.airways import LOBE_NAMES, build_airway, get_case
from jaxbroncho.airways.airway import load_case, save_case
from jaxbroncho.airways.centerline import AirwayImportWarning
from jaxbroncho.airways.compare import _dense, compare_trees, voxelise_airway, write_nifti
from jaxbroncho.airways.load import ImportConfig, airway_from_mask, import_airway, read_mesh
from jaxbroncho.airways.load import main as load_main
from jaxbroncho.airways.report import main as report_main

# A hand-built airway (world frame, mm): trachea, two main bronchi (the right
# short and steep, the left long and flat) and four lobar bronchi.
SEGMENTS = {  # name: (start, end, radius)
    "trachea": ((0, 0, 0), (0, 0, -50), 8.0),
    "RMB": ((0, 0, -50), (-12, 0, -72), 6.0),
    "LMB": ((0, 0, -50), (30, 0, -72), 5.0),
    "RUL": ((-12, 0, -72), (-28, 3, -62), 4.0),
    "BI": ((-12, 0, -72), (-16, -3, -96), 4.5),
    "LUL": ((30, 0, -72), (44, 6, -60), 3.5),
    "LLL": ((30, 0, -72), (38, -4, -96), 4.0),
}
LOBE_OF = {"trachea": "central", "RMB": "central", "LMB": "central", "RUL": "RUL",
           "BI": "central", "LUL": "LUL", "LLL": "LLL"}
# The file's voxels: 0.8 x 0.8 x 1.6 mm, i towards the patient's right, j
# posterior, k cranial ('RPS': the y axis flipped against NIfTI's RAS).
SPACING = (0.8, 0.8, 1.6)


def capsule_sdf(p):
    """(..., 3) world mm -> (...,) mm, the union of the hand-built capsules."""
    d = np.full(p.shape[:-1], np.inf)
    for a, b, r in SEGMENTS.values():
        a, b = np.asarray(a, float), np.asarray(b, float)
        t = np.clip(((p - a) @ (b - a)) / ((b - a) @ (b - a)), 0, 1)
        d = np.minimum(d, np.linalg.norm(p - a - t[..., None] * (b - a), axis=-1) - r)
    return d


def hand_built_affine(shape):
    """RAS affine (mm) of the file: i -> right, j -> posterior, k -> cranial, over the box."""
    lo = np.array([-40.0, -14.0, -106.0])  # world (LAS) box corner, mm
    aff = np.diag([SPACING[0], -SPACING[1], SPACING[2], 1.0])
    # i runs to the patient's right, so voxel i = 0 is the leftmost (largest
    # world x, smallest RAS x); j runs posterior, so j = 0 is the most anterior.
    left_x = lo[0] + (shape[0] - 1) * SPACING[0]
    front_y = lo[1] + (shape[1] - 1) * SPACING[1]
    aff[:3, 3] = [-left_x, front_y, lo[2]]
    return aff


@pytest.fixture(scope="module")
def hand_built(tmp_path_factory):
    """The hand-built mask as a NIfTI file (RPS, anisotropic) and as a LAS .npy."""
    shape = (115, 38, 72)
    aff = hand_built_affine(shape)
    idx = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), -1)
    ras = idx @ aff[:3, :3].T + aff[:3, 3]
    las = ras * np.array([-1.0, 1.0, 1.0])
    mask = capsule_sdf(las) < 0
    folder = tmp_path_factory.mktemp("hand")
    nii = folder / "hand.nii.gz"
    img = nib.Nifti1Image(mask.astype(np.uint8), aff)
    img.header.set_xyzt_units("mm")
    nib.save(img, nii)
    # The same voxels in jaxbroncho's frame (LAS): flip i (right -> left) and j.
    npy = folder / "hand.npy"
    np.save(npy, mask[::-1, ::-1, :])
    return {"nii": str(nii), "npy": str(npy), "mask": mask, "folder": folder}


@pytest.fixture(scope="module")
def hand_airway(hand_built):
    with warnings.catch_warnings():
        warnings.simplefilter("error", AirwayImportWarning)  # a clean mask warns of nothing
        return import_airway(hand_built["nii"])


def _named_branches(airway):
    """Imported branch id of each hand-built segment (nearest end point, world mm)."""
    entry = np.asarray(airway.stats["entry_world_mm"])
    ends = np.asarray(airway.tree.points)[:, -1] * 1e3 + entry
    return {name: int(np.argmin(np.linalg.norm(ends - np.asarray(seg[1]), axis=1)))
            for name, seg in SEGMENTS.items()}


def test_hand_built_mask_imports_to_seven_branches_and_generation_two(hand_airway):
    tree = hand_airway.tree
    assert tree.num_branches == 7
    assert int(np.asarray(tree.generation).max()) == 2
    names = _named_branches(hand_airway)
    assert sorted(names.values()) == list(range(7))  # each segment is its own branch
    gen = np.asarray(tree.generation)
    lobe = np.asarray(tree.lobe)
    entry = np.asarray(hand_airway.stats["entry_world_mm"])
    for name, b in names.items():
        assert LOBE_NAMES[lobe[b]] == LOBE_OF[name], name
        expect = {"trachea": 0, "RMB": 1, "LMB": 1}.get(name, 2)
        assert gen[b] == expect, name
        # Orientation and spacing honoured: the branch ends where it was drawn
        # (a tip is shortened by thinning, by less than its radius).
        end = np.asarray(tree.points[b, -1]) * 1e3 + entry
        assert np.linalg.norm(end - SEGMENTS[name][1]) < SEGMENTS[name][2], name
        r = float(np.median(np.asarray(tree.radius[b]))) * 1e3
        assert abs(r - SEGMENTS[name][2]) < 0.8, (name, r)
    # The entry is the top of the trachea's centerline, on its axis.
    assert np.linalg.norm(entry[:2]) < 1.0 and -8.0 < entry[2] <= 0.5
    assert np.asarray(hand_airway.entry_dir) @ np.array([0, 0, -1.0]) > 0.99


def test_the_grid_is_the_masks_distance(hand_airway):
    import jax
    import jax.numpy as jnp

    from jaxbroncho.airways import grid_distance

    rng = np.random.default_rng(0)
    entry = np.asarray(hand_airway.stats["entry_world_mm"])
    p = rng.uniform([-30, -10, -100], [48, 12, 5], (4000, 3))
    exact = capsule_sdf(p)
    near = np.abs(exact) < 4.0
    q = jnp.asarray((p[near] - entry) * 1e-3, jnp.float32)
    d = np.asarray(jax.vmap(lambda x: grid_distance(hand_airway.grid, x))(q)) * 1e3
    # Voxel masks (0.8 x 0.8 x 1.6 mm) resampled to 0.5 mm: about a voxel.
    assert np.abs(d - exact[near]).max() < 1.0
    assert np.abs(d - exact[near]).mean() < 0.25


def test_round_trip_of_a_generated_tree(small_airway, tmp_path):
    import jax
    import jax.numpy as jnp

    from jaxbroncho.airways import grid_distance

    # The small test anatomy (generations 0-4) voxelised at 0.5 mm (its grid's
    # coarse lattice), written with a flipped x axis and read back.
    mask, origin, h = voxelise_airway(small_airway)
    path = str(tmp_path / "rt.nii")  # uncompressed: quicker
    write_nifti(mask, origin, h, path)
    imported = import_airway(path)
    shift = np.asarray(imported.stats["entry_world_mm"]) * 1e-3
    moved = imported.tree.replace(points=np.asarray(imported.tree.points) + shift)
    rep = compare_trees(small_airway.tree, moved, upto=4)
    assert rep["same_counts"], rep
    assert rep["one_to_one"] and rep["matched_generation_ok"] == 1.0, rep
    assert rep["matched_lobe_ok"] == 1.0, rep
    for way in ("imported_to_original", "original_to_imported"):
        assert rep["dist_mm"][way]["max"] < 1.0, rep
        assert rep["dist_mm"][way]["p95_all"] < 1.0, rep
    assert rep["radius_rel_err_mean"] < 0.06, rep
    # The imported SDF is a distance inside the lumen too: on the original's
    # centerlines (middle halves of generations 1-4) it reads the original's
    # depth to within half a voxel. (Smoothing the whole field read the axis
    # 0.55 mm too shallow on average, and the endoscope touched the wall there.)
    pts = np.asarray(small_airway.tree.points, np.float64)
    gen = np.asarray(small_airway.tree.generation)
    sel = np.flatnonzero((gen >= 1) & (gen <= 4))
    q, ids = _dense(pts[sel], 0.25e-3)
    a, b = pts[sel][ids, 0], pts[sel][ids, -1]
    span = np.linalg.norm(b - a, axis=1)
    mid = (np.linalg.norm(q - a, axis=1) > span / 4) & (np.linalg.norm(q - b, axis=1) > span / 4)
    p = q[mid]
    d_orig = np.asarray(jax.vmap(lambda x: grid_distance(small_airway.grid, x))(
        jnp.asarray(p, jnp.float32)))
    d_imp = np.asarray(jax.vmap(lambda x: grid_distance(imported.grid, x))(
        jnp.asarray(p - shift, jnp.float32)))
    err = np.abs(d_imp - d_orig)  # measured: mean 0.17 mm, p95 0.25 mm
    assert err.mean() < 0.25e-3 and np.percentile(err, 95) < 0.35e-3, (
        err.mean(), np.percentile(err, 95))


def test_case_file_round_trip_and_case_option(hand_airway, tmp_path):
    path = str(tmp_path / "hand.npz")
    save_case(hand_airway, path)
    back = build_airway(path)  # a --case value: the path of a case file
    assert back.config.source.endswith("hand.npz")
    assert get_case(path).source == back.config.source
    for name in ("points", "radius", "parent", "children", "generation", "lobe"):
        np.testing.assert_array_equal(np.asarray(getattr(back.tree, name)),
                                      np.asarray(getattr(hand_airway.tree, name)))
    np.testing.assert_array_equal(np.asarray(back.grid.pool), np.asarray(hand_airway.grid.pool))
    assert load_case(path).stats["trachea_diameter_mm"] == hand_airway.stats[
        "trachea_diameter_mm"]
    with pytest.raises(ValueError, match="imported.*cannot be overridden"):
        get_case(path, seed=3)
    from jaxbroncho.airways.show import main as show_main

    with pytest.raises(SystemExit, match="^airways.show: .*imported.*cannot be overridden"):
        show_main(["--case", path, "--seed", "3", "--out", str(tmp_path / "t.png")])
    from jaxbroncho.env.config import EnvConfig

    assert EnvConfig(case=path, task="LUL:2").case == path
    with pytest.raises(ValueError, match="does not exist"):
        EnvConfig(case=str(tmp_path / "missing.npz"))
    with pytest.raises(ValueError, match="anatomies"):
        EnvConfig(case=path, anatomies=2)


def test_cli_npy_with_spacing_then_report(hand_built, tmp_path, capsys):
    out = str(tmp_path / "case.npz")
    load_main([hand_built["npy"], "--spacing", ",".join(map(str, SPACING)), "--out", out,
               "--json"])
    rep = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert rep["branches"] == 7 and rep["max_generation"] == 2
    report_main(["--case", out, "--json", "--no-mesh"])
    rep = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert rep["branches"] == 7 and rep["max_generation"] == 2
    assert rep["sdf_grid_max_err_mm"] is None  # no analytic field to compare with
    assert rep["tasks"]["UL5"] is None  # no generation-5 branch
    assert rep["lobes"] == ["RUL", "LUL", "LLL"]


def _mesh_of_hand_built(units_scale=1.0):
    from skimage import measure

    h = 1.0  # mm
    lo = np.array([-40.0, -14.0, -106.0])
    shape = (94, 30, 118)
    idx = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), -1)
    vol = capsule_sdf(lo + idx * h)
    verts, faces, _, _ = measure.marching_cubes(vol, 0.0, spacing=(h, h, h))
    v = (verts + lo) * np.array([1.0, -1.0, 1.0])  # LAS -> LPS (the mesh default)
    return trimesh.Trimesh(v * units_scale, faces, process=False)


def test_mesh_in_millimetres_and_in_metres(tmp_path):
    mm = _mesh_of_hand_built()
    path = str(tmp_path / "hand.stl")
    mm.export(path)
    a = import_airway(path)
    assert a.tree.num_branches == 7 and int(np.asarray(a.tree.generation).max()) == 2
    assert a.tree.lobes_present() == ["RUL", "LUL", "LLL"]
    metres = str(tmp_path / "hand_m.ply")
    _mesh_of_hand_built(1e-3).export(metres)
    with pytest.warns(AirwayImportWarning, match="read as metres"):
        v, _, _ = read_mesh(metres)
    v_mm = read_mesh(path)[0]  # the same surface, in metres either way
    np.testing.assert_allclose([v.min(0), v.max(0)], [v_mm.min(0), v_mm.max(0)], atol=1e-6)


def test_bad_mesh_inputs(tmp_path):
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=40.0)
    one_hole = sphere.copy()
    one_hole.update_faces(np.arange(len(sphere.faces)) != 0)
    p = str(tmp_path / "one_hole.stl")
    one_hole.export(p)
    with pytest.warns(AirwayImportWarning, match="holes filled"):
        read_mesh(p)
    open_mesh = sphere.copy()
    open_mesh.update_faces(sphere.triangles_center[:, 2] < 20.0)  # the cap cut off
    p = str(tmp_path / "open.obj")
    open_mesh.export(p)
    with pytest.raises(ValueError, match="not watertight .*open edges"):
        read_mesh(p)
    small = trimesh.creation.icosphere(subdivisions=2, radius=2.5)  # spans 5 units
    p = str(tmp_path / "small.ply")
    small.export(p)
    with pytest.raises(ValueError, match="--units mm or --units m"):
        read_mesh(p)


def test_bad_mask_inputs(hand_built, tmp_path):
    with pytest.raises(ValueError, match="mask is empty"):
        airway_from_mask(np.zeros((20, 20, 20), bool), 1e-3, np.zeros(3))
    with pytest.raises(ValueError, match=r"box is \d+x\d+x\d+ voxels .* needs about .* GiB"):
        import_airway(hand_built["nii"], ImportConfig(max_bytes=2**20))
    with pytest.raises(ValueError, match="needs its voxel spacing"):
        import_airway(hand_built["npy"])
    mask = hand_built["mask"][::-1, ::-1, :].copy()
    mask[2:6, 2:6, 2:6] = True  # a speck far from the airway
    with pytest.warns(AirwayImportWarning, match="2 disconnected components; kept the largest"):
        a = airway_from_mask(mask, np.asarray(SPACING) * 1e-3, np.zeros(3))
    assert a.tree.num_branches == 7


def test_cli_errors_are_one_line(tmp_path):
    empty = str(tmp_path / "empty.npy")
    np.save(empty, np.zeros((8, 8, 8), np.uint8))
    with pytest.raises(SystemExit, match="^airways.load: the airway mask is empty"):
        load_main([empty, "--spacing", "1", "--out", str(tmp_path / "x.npz")])
    with pytest.raises(SystemExit, match="--out .*must end in .npz"):
        load_main([empty, "--spacing", "1", "--out", str(tmp_path / "x.nii")])
    with pytest.raises(SystemExit, match="does not exist"):
        load_main([str(tmp_path / "nope.nii.gz"), "--out", str(tmp_path / "x.npz")])


def test_a_branch_point_moves_to_where_the_branches_meet():
    # A Y whose skeleton, as thinning leaves it, runs 3 mm past the true branch
    # point b = 0 before it splits, then bends onto the children's lines.
    from jaxbroncho.airways.centerline import relocate_junction

    mm = 1e-3
    down = np.array([0.0, 0.0, -1.0])
    t = np.linspace(0.0, 20.0, 81)[:, None] * mm
    j = 3 * mm * down  # the skeleton's branch point
    parent = np.concatenate([(20 * mm - t[:-1]) * -down, [j]])  # from z = 20 mm down
    kids = []
    for side in (1.0, -1.0):
        u = np.array([side * np.sin(0.5), 0.0, -np.cos(0.5)])
        line = t * u  # the true child centerline from b
        bend = line[(np.linalg.norm(line, axis=1) > 5 * mm)]  # off the zone: on the line
        kids.append(np.concatenate([[j], bend]))
    new_parent, new_kids = relocate_junction(parent, kids, reach=2 * mm)
    assert np.linalg.norm(new_parent[-1]) < 0.05 * mm
    for k in new_kids:
        np.testing.assert_allclose(k[0], new_parent[-1])
    # Nothing to fit outside the zone: left as it was.
    same_parent, same_kids = relocate_junction(parent[-3:], kids, reach=2 * mm)
    assert np.array_equal(same_parent, parent[-3:])
    assert all(np.array_equal(a, b) for a, b in zip(same_kids, kids, strict=True))
