"""Tests of the gradient-based analysis: sensitivity Jacobians against central finite
differences, and identification of both Young's moduli from observed shapes.

All in float64 (as ``physics.validate``'s gradient check) on the tiny robot of
tests/physics. Compilation is what costs: two programs (``sensitivity`` and
``identify_moduli``), compiled once in module fixtures. The free-space grid is
the tube's own grid with its lumen table emptied (``free_space_grid(like=tube)``),
and the robots start from their unsolved rest shapes (``init_state``
before its solve, which ``sensitivity`` does), so the same two programs serve
the tube, free space and every start.
"""

import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxbroncho.airways.sdf import Capsules, bake_capsules
from jaxbroncho.analysis import (
    SysIdConfig,
    identifiability,
    identify_moduli,
    sensitivity,
)
from jaxbroncho.physics import (
    Actuation,
    RobotConfig,
    free_space_grid,
    init_state,
    make_model,
    rod,
    with_youngs_moduli,
)

# The tiny robot of tests/physics, solved to float64 precision: at tol 1e-12 a
# probe 1e-6 from the base could stop within the tolerance of its damped linear
# warm start (errors up to 1e-4). The force limit is out of reach so that no
# probe stalls.
CFG = RobotConfig(n_sheath=8, n_endo=4, max_iters=60, tol=1e-14, rtol=1e-12, force_limit=100.0)
DT = jnp.float64
FIELDS = ("nodes", "tip_position", "tip_direction", "contact_force", "contact_force_max",
          "contact_force_sum")
# S-bend in the 5 mm tube: the sheath section leans on one side, the endoscope
# tip on the other (two samples in contact), with a small tip load on top.
CONTACT_ACT = [0.06, 0.25, 0.0, 0.04, -1.0, 0.1]
CONTACT_LOAD = [0.0, 2e-3, 0.0]
# Identification: four actuations bending both sections, extensions 1.5-5 cm,
# each under a known tip load of 20-30 mN, in free space.
SYSID_ACTS = [[0.06, 0.3, 0.0, 0.03, 0.5, 0.0],
              [0.06, 0.0, 0.3, 0.015, 0.0, 0.6],
              [0.08, -0.3, 0.1, 0.02, -0.4, 0.3],
              [0.05, 0.2, -0.2, 0.05, 0.3, -0.5]]
SYSID_LOADS = [[0.03, 0.0, 0.0], [0.0, 0.03, 0.0], [-0.02, 0.02, 0.0], [0.02, -0.02, 0.01]]
SETTINGS = SysIdConfig(steps=30)


@pytest.fixture(scope="module")
def sim():
    """Tube and free space (same array shapes), the float64 model, a zero ``RobotState``
    of its shapes, the sensitivity program."""
    caps = Capsules(a=np.asarray([[[0.0, 0.0, 0.01]]]), b=np.asarray([[[0.0, 0.0, -0.12]]]),
                    ra=np.full((1, 1), 5e-3), rb=np.full((1, 1), 5e-3), k=np.full((1,), 1e-3))
    tube = bake_capsules(caps, spacing=0.5e-3, band=3e-3)
    with jax.enable_x64(True):
        free = free_space_grid(like=tube)
        model, entry, down = make_model(CFG, DT), jnp.zeros(3, DT), jnp.asarray([0, 0, -1.0], DT)
        shapes = jax.eval_shape(init_state, model, free, entry, down)  # traced, not compiled
        return dict(
            tube=tube, free=free, model=model, entry=entry, down=down,
            truth=np.asarray([CFG.sheath_E, CFG.endo_E]),
            zero=jax.tree_util.tree_map(lambda x: jnp.zeros(x.shape, x.dtype), shapes),
            sens=jax.jit(sensitivity, static_argnames="config"),
        )


def _moduli_model(sim, moduli):
    e = jnp.asarray(moduli, DT)
    return with_youngs_moduli(sim["model"], e[0], e[1], CFG)


def _at_rest(sim, model, act):
    """The unsolved rest shape of ``act`` (6,), as ``init_state`` starts its solve."""
    a = Actuation.from_vector(jnp.asarray(act, DT))
    lay = rod.layout(model, a)
    return sim["zero"].replace(actuation=a, solved_actuation=a, theta=lay.rest, rest=lay.rest,
                               arc=lay.arc)


@pytest.fixture(scope="module")
def contact_case(sim):
    """Jacobians at the S-bend in the tube, and central differences of the same outputs.

    Inputs x = (actuation (6,), E / E_0 (2,)); each output's Jacobian is
    compared on the actuation columns and, in units per relative change of a
    modulus, on the two moduli columns.
    """
    t0 = time.time()
    with jax.enable_x64(True):
        m, tube, entry, down = sim["model"], sim["tube"], sim["entry"], sim["down"]
        load = jnp.asarray(CONTACT_LOAD, DT)
        s = sim["sens"](m, CFG, tube, _at_rest(sim, m, CONTACT_ACT), entry, down, load)
        jac = {f: np.concatenate([np.asarray(getattr(s.wrt_actuation, f)),
                                  np.asarray(getattr(s.wrt_moduli, f)) * sim["truth"]], -1)
               for f in FIELDS}

        def value(x):  # (8,) -> Response at x, solved from its rest shape as the base was
            probe = _moduli_model(sim, x[6:] * sim["truth"])
            return sim["sens"](probe, CFG, tube, _at_rest(sim, probe, x[:6]), entry, down,
                               load).value

        x0 = np.concatenate([CONTACT_ACT, [1.0, 1.0]])
        # Steps: 1e-6 m or rad; 1e-5 relative for the moduli, whose outputs move less
        # (there the solver's stopping error, not the truncation, would dominate).
        eps = np.asarray([1e-6] * 6 + [1e-5] * 2)
        cols = []
        for i in range(8):
            dx = np.zeros(8)
            dx[i] = eps[i]
            hi, lo = value(x0 + dx), value(x0 - dx)
            cols.append({f: (np.asarray(getattr(hi, f)) - np.asarray(getattr(lo, f)))
                         / (2 * eps[i]) for f in FIELDS})
        fd = {f: np.stack([c[f] for c in cols], -1) for f in FIELDS}
        return dict(state=s.state, value=s.value, jac=jac, fd=fd, seconds=time.time() - t0)


def test_sensitivity_matches_finite_differences(contact_case):
    """Every Jacobian ``sensitivity`` returns, against central differences."""
    c = contact_case
    assert bool(c["state"].converged) and not bool(c["state"].stalled)
    force = np.asarray(c["value"].contact_force)
    assert int(np.sum(force > 0)) >= 2  # the wall is in the Jacobians
    assert float(c["value"].contact_force_max) == pytest.approx(force.max())
    errors = {}
    for f in FIELDS:
        for part, cols in (("actuation", slice(0, 6)), ("moduli", slice(6, 8))):
            j, d = c["jac"][f][..., cols], c["fd"][f][..., cols]
            assert np.linalg.norm(d) > 0.0, (f, part)
            errors[f, part] = float(np.linalg.norm(j - d) / np.linalg.norm(d))
    print("FD relative errors:", {f"{k[0]}/{k[1]}": f"{v:.1e}" for k, v in errors.items()},
          f"({c['seconds']:.1f} s)")
    assert max(errors.values()) < 1e-5, errors


@pytest.fixture(scope="module")
def sysid_case(sim):
    """Observed shapes under known loads, their identifiability, and the identification.

    The observations are the equilibria at the true moduli (the config's);
    identification starts 30% off both (sheath +30%, endoscope -30%).
    """
    t0 = time.time()
    with jax.enable_x64(True):
        m, free, entry, down = sim["model"], sim["free"], sim["entry"], sim["down"]
        acts = jnp.asarray(SYSID_ACTS, DT)
        loads = jnp.asarray(SYSID_LOADS, DT)

        def observe(model, load_scale):  # -> (K, N+1, 3) m, (K, N+1, 3, 2) m per unit ln E
            nodes, jacs = [], []
            for a, f in zip(acts, loads, strict=True):
                s = sim["sens"](model, CFG, free, _at_rest(sim, model, a), entry, down,
                                f * load_scale)
                assert bool(s.state.converged) and float(s.value.contact_force_sum) == 0.0
                nodes.append(np.asarray(s.value.nodes))
                jacs.append(np.asarray(s.wrt_moduli.nodes) * np.asarray(s.moduli))
            return np.stack(nodes), np.stack(jacs)

        observed, jac_loaded = observe(m, 1.0)
        _, jac_free = observe(m, 0.0)
        guess = sim["truth"] * np.asarray([1.3, 0.7])
        guess_model = _moduli_model(sim, guess)
        at_guess, jac_guess = observe(guess_model, 1.0)
        starts = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *[
            _at_rest(sim, guess_model, a) for a in acts])
        fit = jax.jit(identify_moduli, static_argnames=("config", "settings"))
        res = fit(m, CFG, free, entry, down, acts, loads, jnp.asarray(observed, DT),
                  jnp.asarray(guess, DT), SETTINGS, starts)
        jax.block_until_ready(res)
        # The first step's gradient by hand from the forward-mode Jacobians (which
        # test_sensitivity_matches_finite_differences checks against central
        # differences): loss = mean over actuations and nodes of |r|^2 / L^2, so
        # dloss/du_i = 2 mean(r . dnodes/dln E_i) / L^2.
        r = at_guess - observed
        grad0 = 2 * np.einsum("knx,knxi->i", r, jac_guess) / (r.shape[0] * r.shape[1]) \
            / SETTINGS.length_scale ** 2
        return dict(res=jax.tree_util.tree_map(np.asarray, res), guess=guess, grad0=grad0,
                    sv_loaded=np.asarray(identifiability(jac_loaded)),
                    sv_free=np.asarray(identifiability(jac_free)), seconds=time.time() - t0)


def test_loads_make_both_moduli_identifiable(sysid_case):
    """Unloaded shapes see the ratio of the moduli only (the sheath's share of the rest curvature
    where both tubes bend); a known tip load makes both visible."""
    loaded, free = sysid_case["sv_loaded"], sysid_case["sv_free"]
    print(f"singular values (m per unit ln E): loaded {loaded}, unloaded {free}")
    assert loaded[1] > 0.3 * loaded[0] and loaded[1] > 1e-3
    assert free[1] < 1e-9 * free[0]


def test_identify_moduli_recovers_both_from_30_percent_off(sysid_case):
    res, truth = sysid_case["res"], np.asarray([CFG.sheath_E, CFG.endo_E])
    rel = res.moduli / truth - 1.0
    first = int(np.argmax(np.all(np.abs(res.moduli_history / truth - 1.0) < 0.05, axis=1)))
    print(f"identified {res.moduli / 1e6} MPa (truth {truth / 1e6}), relative error {rel}, "
          f"within 5% from step {first}, loss {res.loss[0]:.3g} -> {res.loss[-1]:.3g}, "
          f"rms {res.rms_error[0] * 1e3:.3g} -> {res.rms_error[-1] * 1e3:.3g} mm "
          f"({sysid_case['seconds']:.1f} s)")
    np.testing.assert_allclose(res.moduli_history[0], sysid_case["guess"], rtol=1e-12)
    # The reverse-mode gradient Adam steps on, against the forward-mode one.
    assert np.all(np.abs(sysid_case["grad0"]) > 0)
    np.testing.assert_allclose(res.grad[0], sysid_case["grad0"], rtol=1e-5)
    assert bool(np.all(res.converged))
    assert np.all(np.abs(rel) < 0.05), rel
    assert res.loss[-1] < 1e-3 * res.loss[0]


def test_bad_input_is_refused_before_tracing(sim):
    m, free, entry, down = sim["model"], sim["free"], sim["entry"], sim["down"]
    with jax.enable_x64(True):
        # A state of the right shapes: the checks refuse before anything is traced.
        state = sim["zero"].replace(actuation=Actuation.from_vector(m.act_init))
        with pytest.raises(ValueError, match="entry must have shape"):
            sensitivity(m, CFG, free, state, entry[:2], down)
        with pytest.raises(ValueError, match="tip_force must have shape"):
            sensitivity(m, CFG, free, state, entry, down, jnp.zeros(2))
        with pytest.raises(ValueError, match="must be finite and > 0 Pa"):
            sensitivity(_moduli_model(sim, [-1.0, 307e6]), CFG, free, state, entry, down)
        with pytest.raises(ValueError, match="insertion"):
            sensitivity(m, CFG, free, state.replace(actuation=Actuation.from_vector(
                jnp.asarray([1.0, 0, 0, 0.01, 0, 0], DT))), entry, down)
        acts = jnp.asarray(SYSID_ACTS, DT)
        loads = jnp.asarray(SYSID_LOADS, DT)
        obs = jnp.zeros((4, m.n_elements + 1, 3), DT)
        good = jnp.asarray(sim["truth"], DT)
        with pytest.raises(ValueError, match="actuations must have shape"):
            identify_moduli(m, CFG, free, entry, down, acts[:, :5], loads, obs, good)
        with pytest.raises(ValueError, match="tip_forces must have shape"):
            identify_moduli(m, CFG, free, entry, down, acts, loads[:3], obs, good)
        with pytest.raises(ValueError, match="observed must have shape"):
            identify_moduli(m, CFG, free, entry, down, acts, loads, obs[:, :5], good)
        with pytest.raises(ValueError, match="guess"):
            identify_moduli(m, CFG, free, entry, down, acts, loads, obs, good.at[1].set(0.0))
        with pytest.raises(ValueError, match="must be finite"):
            identify_moduli(m, CFG, free, entry, down, acts, loads, obs.at[0, 0, 0].set(np.nan),
                            good)
    with pytest.raises(ValueError, match="SysIdConfig.steps"):
        SysIdConfig(steps=0)
    with pytest.raises(ValueError, match="SysIdConfig.b1"):
        SysIdConfig(b1=1.0)
    with pytest.raises(ValueError, match="trailing axis of 2"):
        identifiability(np.zeros((4, 3)))
