"""Validation of the robot mechanics against independent references.

``python -m jaxbroncho.physics.validate --json`` prints one JSON object (last
line) with:

* ``arc_rel_err``: endoscope bending section outside the sheath, actuated by
  its cables (a pure end moment M = EI * bend / L_b), against the circular
  arc; |tip - tip_ref| / |tip_ref - tip_straight|.
* ``cantilever_rel_err``: small dead tip load on the straight clamped rod
  (sheath E, I, with the endoscope inside it as in the robot, and the 2 mm
  minimum endoscope extension) against Euler-Bernoulli, P int (L-s)^2/EI ds
  (= P L^3 / 3 EI for uniform EI); relative error of the deflection.
* ``large_deflection_rel_err``: tip load with P L^2 / EI = 3 against the
  elastica (shooting with scipy's ``solve_ivp``), same norm as the arc.
* ``max_penetration_mm``, ``converged_fraction``, ``nan_steps``: over random
  action rollouts in the default airway (insert-biased random policy),
  contact through its baked ``ContactField``.
* ``grad_fd_rel_err``: jax.jacrev of the tip position with respect to the
  six actuation values and the two Young's moduli, against central finite
  differences, in float64, in free space and leaning on a tube wall.
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp
import numpy as np
from scipy.integrate import solve_ivp
from scipy.optimize import brentq

from jaxbroncho.physics import (
    Actuation,
    RobotConfig,
    free_space_grid,
    init_state,
    make_model,
    solve,
    step,
    with_youngs_moduli,
)

# One robot for the three analytic cases, so that they share one compiled solve:
# 40 sheath elements for the cantilever and the elastica, 24 in the endoscope for
# its arc (each case's own loads and actuation are arguments).
ANALYTIC = RobotConfig(n_sheath=40, n_endo=24, max_iters=80, tol=1e-9)


def _solve_free(cfg, act, tip_force, dtype, grid):
    model = make_model(cfg, dtype)
    entry = jnp.zeros(3, dtype)
    down = jnp.asarray([0.0, 0.0, -1.0], dtype)
    s0 = init_state(model, grid, entry, down)
    s = solve(model, grid, s0.replace(actuation=act), entry, down, tip_force)
    return s


# (cfg, dtype static): one compiled solve for the three cases, as they share ANALYTIC.
_solve = jax.jit(_solve_free, static_argnums=(0, 3))


def _act(ins, sb, ext, eb, dtype):
    return Actuation(jnp.asarray(ins, dtype), jnp.asarray(sb, dtype), jnp.asarray(ext, dtype),
                     jnp.asarray(eb, dtype))


def arc_case(dtype=jnp.float32) -> float:
    cfg = ANALYTIC
    ls, e, bend = 0.05, 0.05, 1.2
    lb = cfg.endo_bend_length
    s = _solve(
        cfg, _act(ls, [0.0, 0.0], e, [bend, 0.0], dtype), jnp.zeros(3, dtype), dtype,
        free_space_grid())
    # World frame: z down the entry is -z; local x = world x.
    straight = ls + e - lb
    rad = lb / bend
    ref = np.array([rad * (1 - np.cos(bend)), 0.0, -(straight + rad * np.sin(bend))])
    tip0 = np.array([0.0, 0.0, -(ls + e)])
    tip = np.asarray(s.nodes[-1], np.float64)
    return float(np.linalg.norm(tip - ref) / np.linalg.norm(ref - tip0))


def _composite(cfg, ls, e):
    eis = cfg.sheath_E * cfg.sheath_I + cfg.endo_E * cfg.endo_I
    eie = cfg.endo_E * cfg.endo_I
    return eis, eie, ls + e


def cantilever_case(dtype=jnp.float32) -> float:
    cfg = ANALYTIC
    ls, e, p = 0.1, cfg.extension_min, 1e-2
    eis, eie, length = _composite(cfg, ls, e)
    s = _solve(
        cfg, _act(ls, [0.0, 0.0], e, [0.0, 0.0], dtype), jnp.asarray([p, 0.0, 0.0], dtype),
        dtype, free_space_grid())
    # delta = P int_0^L (L - s)^2 / EI(s) ds, piecewise.
    ref = p * ((length**3 - e**3) / (3 * eis) + e**3 / (3 * eie))
    return float(abs(float(s.nodes[-1, 0]) - ref) / ref)


def elastica(eis, eie, ls, length, force):
    """Planar elastica, clamped at s=0 along +z, dead tip load (fx, fz) [N]; tip (x, z) [m].

    Shooting on the base moment m0: the state (x, z, angle from +z towards +x,
    moment) is integrated (DOP853, rtol 1e-12) over the sheath [0, ls] and the
    bare endoscope [ls, length] separately, since EI jumps at ls, and m0 is
    the root of the free tip's moment m(length) = 0 (``brentq`` within
    |m0| <= |F| length, the most a tip load can bend the base by). A
    collocation solver (``solve_bvp``) never meets its tolerance across that
    jump: it hit its 200,000-node limit in about 13 s for the same answer to
    1e-12 m.
    """
    fx, fz = force

    def rhs(ei):
        def f(s, y):
            x, z, a, m = y
            return [np.sin(a), np.cos(a), m / ei, -(np.cos(a) * fx - np.sin(a) * fz)]
        return f

    def tip(m0):
        y = np.array([0.0, 0.0, 0.0, m0])
        for (a, b), ei in (((0.0, ls), eis), ((ls, length), eie)):
            if b > a:
                y = solve_ivp(rhs(ei), (a, b), y, method="DOP853", rtol=1e-12,
                              atol=1e-14).y[:, -1]
        return y

    bound = np.hypot(fx, fz) * length
    m0 = brentq(lambda m: tip(m)[3], -bound, bound, xtol=1e-15, rtol=1e-14)
    x, z = tip(m0)[:2]
    return x, z


def large_deflection_case(dtype=jnp.float32) -> float:
    cfg = ANALYTIC
    ls, e = 0.1, cfg.extension_min
    eis, eie, length = _composite(cfg, ls, e)
    p = 3.0 * eis / length**2
    s = _solve(
        cfg, _act(ls, [0.0, 0.0], e, [0.0, 0.0], dtype), jnp.asarray([p, 0.0, 0.0], dtype),
        dtype, free_space_grid())
    x, z = elastica(eis, eie, ls, length, (p, 0.0))
    ref = np.array([x, 0.0, -z])
    tip0 = np.array([0.0, 0.0, -length])
    tip = np.asarray(s.nodes[-1], np.float64)
    return float(np.linalg.norm(tip - ref) / np.linalg.norm(ref - tip0))


def bent_tube_grid():
    """A tube of radius 5 mm down -z for 6 cm, then bending 60 deg towards +x."""
    from jaxbroncho.airways.sdf import Capsules, bake_capsules

    pts = [np.array([0.0, 0.0, 0.01]), np.array([0.0, 0.0, -0.06])]
    ang = 0.0
    for i in range(14):
        if i < 6:
            ang += np.deg2rad(10.0)
        pts.append(pts[-1] + 0.01 * np.array([np.sin(ang), 0.0, -np.cos(ang)]))
    pts = np.asarray(pts)
    n = len(pts) - 1
    caps = Capsules(a=jnp.asarray(pts[:-1])[None], b=jnp.asarray(pts[1:])[None],
                    ra=jnp.full((1, n), 5e-3), rb=jnp.full((1, n), 5e-3), k=jnp.asarray([1e-3]))
    return bake_capsules(caps, spacing=0.5e-3, band=3e-3)


def default_airway():
    """(grid, entry, entry_dir, name): the default airway, or the bent tube if absent."""
    try:
        from jaxbroncho.airways import build_airway, get_case

        airway = build_airway(get_case("default"))
        return airway.grid, jnp.asarray(airway.entry, jnp.float32), jnp.asarray(
            airway.entry_dir, jnp.float32), "default_airway"
    except Exception as exc:  # the airway generator is absent or failing: say so
        print(f"default airway unavailable ({type(exc).__name__}: {exc}); using the bent tube")
        return bent_tube_grid(), jnp.zeros(3), jnp.asarray([0.0, 0.0, -1.0]), "bent_tube"


def random_actions(key, shape, p_insert=0.4):
    """Insert-biased random policy: sheath or endoscope insert with p_insert, else uniform."""
    k1, k2, k3 = jax.random.split(key, 3)
    uniform = jax.random.randint(k1, shape, 0, 12)
    insert = jnp.where(jax.random.bernoulli(k2, 0.5, shape), 0, 6)
    return jnp.where(jax.random.uniform(k3, shape) < p_insert, insert, uniform)


def rollouts(batch=32, steps=100, seed=0):
    from jaxbroncho.physics.wall import contact_field

    grid, entry, entry_dir, name = default_airway()
    grid = contact_field(grid)  # the wall as the bench and the env step it
    model = make_model(RobotConfig())
    s0 = init_state(model, grid, entry, entry_dir)
    states = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (batch,) + x.shape), s0)
    acts = random_actions(jax.random.PRNGKey(seed), (steps, batch))

    @jax.jit
    def run(states, acts):
        def body(st, a):
            st = jax.vmap(step, in_axes=(None, None, 0, 0, None, None))(
                model, grid, st, a, entry, entry_dir)
            return st, (st.penetration, st.converged, st.nonfinite)

        return jax.lax.scan(body, states, acts)

    _, (pen, conv, bad) = run(states, acts)
    return {
        "rollout_airway": name,
        "rollout_batch": batch,
        "rollout_steps": steps,
        "max_penetration_mm": float(jnp.max(pen)) * 1e3,
        "converged_fraction": float(jnp.mean(conv)),
        "nan_steps": int(jnp.sum(bad)),
    }


def _grad_case(grid, act_vec, tip_force):
    dt = jnp.float64
    cfg = RobotConfig(max_iters=60, tol=1e-12, rtol=1e-10)
    base = make_model(cfg, dt)
    entry = jnp.zeros(3, dt)
    down = jnp.asarray([0.0, 0.0, -1.0], dt)
    s0 = init_state(base, grid, entry, down,
                    Actuation.from_vector(jnp.asarray(act_vec, dt)))
    scale = jnp.asarray([cfg.sheath_E, cfg.endo_E], dt)

    def tip(params):
        act = Actuation.from_vector(params[:6])
        model = with_youngs_moduli(base, params[6] * scale[0], params[7] * scale[1], cfg)
        s = solve(model, grid, s0.replace(actuation=act), entry, down, tip_force)
        return s.nodes[-1]

    x = jnp.concatenate([jnp.asarray(act_vec, dt), jnp.ones(2, dt)])
    jad = jax.jit(jax.jacrev(tip))(x)
    f = jax.jit(tip)
    eps = np.array([1e-5, 1e-5, 1e-5, 1e-5, 1e-5, 1e-5, 1e-5, 1e-5])
    cols = []
    for i in range(8):
        dx = jnp.zeros(8, dt).at[i].set(eps[i])
        cols.append((f(x + dx) - f(x - dx)) / (2 * eps[i]))
    jfd = jnp.stack(cols, axis=1)
    err = jnp.linalg.norm(jad - jfd, axis=0) / jnp.maximum(jnp.linalg.norm(jfd, axis=0), 1e-12)
    return float(jnp.max(err))


def grad_case() -> float:
    with jax.enable_x64(True):
        free = _grad_case(free_space_grid(), [0.08, 0.3, -0.2, 0.03, 0.5, 0.4],
                          jnp.asarray([2e-3, -1e-3, 0.0], jnp.float64))
        wall = _grad_case(bent_tube_grid(), [0.09, 0.6, 0.0, 0.02, 0.4, 0.2],
                          jnp.zeros(3, jnp.float64))
    return max(free, wall)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object last")
    ap.add_argument("--batch", type=int, default=32, help="rollout robots")
    ap.add_argument("--steps", type=int, default=100, help="rollout steps per robot")
    args = ap.parse_args(argv)
    t0 = time.time()
    out = {
        "arc_rel_err": arc_case(),
        "cantilever_rel_err": cantilever_case(),
        "large_deflection_rel_err": large_deflection_case(),
    }
    out.update(rollouts(args.batch, args.steps))
    out["grad_fd_rel_err"] = grad_case()
    out["dtype"] = "float32 (grad_fd in float64)"
    out["seconds"] = time.time() - t0
    if not args.json:
        for k, v in out.items():
            print(f"{k:28s} {v}")
    print(json.dumps(out))


if __name__ == "__main__":
    main()
