"""Speed of the physics: ``python -m jaxbroncho.bench physics`` (``bench_physics``).

Batched quasi-static steps with contact in the default airway, timed after
compilation, beside the MuJoCo peer (``physics.peer``) doing the same actions;
``physics_stages`` times each stage of the solver. The report follows the
project's bench contract (``what``, ``batch``, ``seconds``, ``per_s``,
``compile_s``, ``devices``, and ``peer``, ``peer_per_s``, ``ratio``).
"""

from __future__ import annotations

import os
import time

import jax
import jax.numpy as jnp
import numpy as np


def _median_seconds(fn, args, repeats):
    jax.block_until_ready(fn(*args))  # compile and warm
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t)
    return float(np.median(times))


def physics_stages(model, grid, states, actions, entry, entry_dir, repeats: int = 5) -> dict:
    """Median wall time per robot (us) of each stage of one batched physics step.

    Each stage of ``robot.step`` runs on its own as one jitted ``vmap`` over
    the batch; the stages are cumulative programs, so each figure is a
    difference of two timings:

    - ``search_start``: the actuation applied and the linearised warm start
      (``solver._search_start``: one forward-mode evaluation, two linear
      solves for the predicted move, one evaluation of the guess);
    - ``newton_iteration``: one Newton iteration of the stall search with
      every lane iterating (Jacobian, chain solve, two line-search
      evaluations), from the start plus 1 and plus 4 iterations;
    - ``tail``: the stall search under its batch rule minus the start and
      four iterations for all lanes (the robots that need more than four
      iterations, in the compacted buffers);
    - ``finish``: the full step minus the stall search (implicit-derivative
      wrapper, final evaluation, new state);
    - ``lu_solve``: one batched dense solve of the (2N, 2N) damped Jacobians
      of these states alone (LAPACK ``getrf`` per matrix), the solver's
      before ``Chain.solve``;
    - ``chain_solve``: the same systems solved from their generators
      (``newton.Chain.solve``, O(N) elimination with
      ``newton.DIRECTION_REFINE`` refinement steps, as a Newton direction
      is solved).

    Medians of ``repeats`` calls damp the noise of a shared machine (10%
    between runs is common) without removing it. The differences mean
    something at bench batches (hundreds of robots or more); for a few
    robots fixed per-call costs dominate and they can come out negative.

    Args:
      model: ``RobotModel``; grid: the wall (``ContactField`` or SDF grid).
      states: ``RobotState`` batched on axis 0 (B robots).
      actions: (B,) int32 actions, applied to ``states`` by every stage.
      entry: (3,) m, entry_dir: (3,) unit, world.
      repeats: timed calls per stage (>= 1).
    Returns:
      dict of floats, us per robot: ``step``, ``search_start``,
      ``newton_iteration``, ``tail``, ``finish``, ``lu_solve``, ``chain_solve``
      and ``batch``.
    """
    from jaxbroncho.physics import newton, rod, solver
    from jaxbroncho.physics.robot import apply_action, step

    if repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats}")
    batch = int(states.theta.shape[0])
    if tuple(actions.shape) != (batch,):
        raise ValueError(f"actions must be ({batch},), one per robot, got {tuple(actions.shape)}")
    entry = jnp.asarray(entry, states.theta.dtype)
    entry_dir = jnp.asarray(entry_dir, states.theta.dtype)
    base = rod.base_frame(entry_dir)
    tip_force = jnp.zeros(3, states.theta.dtype)

    def start(st, a):
        return solver._search_start(model, grid, apply_action(model, st, a), entry, base,
                                    tip_force)

    def iterate(st, a, n):
        s, c = start(st, a)
        return solver._search_iterate(model, grid, s, c.replace(done=jnp.zeros((), bool)), n)

    def search(st, a):
        return solver.stall_search(model, grid, apply_action(model, st, a), entry, base,
                                   tip_force)

    def full(st, a):
        return step(model, grid, st, a, entry, entry_dir)

    def system(st, a):
        st = apply_action(model, st, a)
        lay = rod.layout(model, st.solved_actuation)
        prob = newton.Problem(model, grid, entry, base, tip_force)
        ev = prob.eval(st.theta, lay)
        ch = newton.jacobian(lay, ev.kin, ev.phi > 0.0, ev.phi, ev.normal, (ev.dn, ev.dphi),
                             ev.w, model.contact_stiffness)
        return ch, -ev.r

    def timed(f, *args):
        return _median_seconds(jax.jit(jax.vmap(f)), args, repeats) / batch * 1e6

    t_step = timed(full, states, actions)
    t_start = timed(start, states, actions)
    t_one = timed(lambda st, a: iterate(st, a, 1), states, actions)
    t_four = timed(lambda st, a: iterate(st, a, 4), states, actions)
    t_search = timed(search, states, actions)
    chains, rhs = jax.jit(jax.vmap(system))(states, actions)
    mats = jax.jit(jax.vmap(lambda ch: ch.damped(newton.MU_START)))(chains)
    t_lu = timed(jnp.linalg.solve, mats, rhs.reshape(batch, -1))
    t_chain = timed(lambda ch, b: ch.solve(newton.MU_START, b, refine=newton.DIRECTION_REFINE),
                    chains, rhs)
    return {
        "batch": batch,
        "step": t_step,
        "search_start": t_start,
        "newton_iteration": (t_four - t_one) / 3.0,
        "tail": t_search - t_four,
        "finish": t_step - t_search,
        "lu_solve": t_lu,
        "chain_solve": t_chain,
    }


def bench_physics(batch: int, steps: int, warmup: int, n_sheath: int | None = None,
                  n_endo: int | None = None, stages: bool = False) -> dict:
    """Vmapped quasi-static steps with contact under random actions, and the MuJoCo peer.

    JAX: one jitted ``vmap(step)`` over the batch per env step (warm-started
    Newton to the residual tolerance, the stall search's batch rule running
    the robots still iterating in compacted buffers, contact against the
    airway's ``ContactField``), timed over
    ``steps`` env steps after a compile step and ``warmup`` untimed steps
    (so the robots are inside the airway, many of them touching the wall).
    Peer: ``physics.peer``, one catheter on one thread, each env step = one
    action + 200 implicit 1 ms MuJoCo steps (run to rest), timed over the same
    number of actions. ``n_sheath`` / ``n_endo`` set the element counts
    (default ``RobotConfig``'s 20 and 12; the peer gets the same number of
    segments), the discretisation's speed against its accuracy (docs/physics.md).
    ``stages`` adds ``stages_us_per_robot``, the median
    time of each solver stage on the final states (``physics_stages``).
    """
    from jaxbroncho.physics import RobotConfig, init_state, make_model, step
    from jaxbroncho.physics.peer import bench_peer
    from jaxbroncho.physics.validate import default_airway, random_actions
    from jaxbroncho.physics.wall import contact_field

    grid, entry, entry_dir, name = default_airway()
    grid = contact_field(grid)  # baked once per airway, outside the timing
    cfg = RobotConfig(**{k: v for k, v in (("n_sheath", n_sheath),
                                           ("n_endo", n_endo)) if v is not None})
    model = make_model(cfg)
    s0 = jax.jit(init_state)(model, grid, entry, entry_dir)
    states = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (batch,) + x.shape), s0)
    f = jax.jit(jax.vmap(step, in_axes=(None, None, 0, 0, None, None)))
    acts = random_actions(jax.random.PRNGKey(0), (warmup + steps + 1, batch))
    t = time.perf_counter()
    states = jax.block_until_ready(f(model, grid, states, acts[0], entry, entry_dir))
    compile_s = time.perf_counter() - t
    # Untimed warm-up steps carry the robots from the entry, where nothing
    # touches, into the airway, so the timed steps see contact.
    for i in range(1, warmup + 1):
        states = f(model, grid, states, acts[i], entry, entry_dir)
    in_contact = float(jnp.mean(jnp.max(states.contact_force, -1) > 0))
    acts = acts[warmup:]
    t = time.perf_counter()
    conv = []
    for i in range(1, steps + 1):
        states = f(model, grid, states, acts[i], entry, entry_dir)
        conv.append(states.converged)
    jax.block_until_ready(states)
    seconds = time.perf_counter() - t
    per_s = batch * steps / seconds
    stage_us = None
    if stages:
        nxt = random_actions(jax.random.PRNGKey(1), (1, batch))[0]  # one more step
        stage_us = physics_stages(model, grid, states, nxt, entry, entry_dir)
    peer = bench_peer(cfg.n_sheath + cfg.n_endo, 0.1, cfg.endo_diameter / 2,
                      cfg.endo_E * cfg.endo_I, cfg.step_bend,
                      np.asarray(acts[:, 0]).repeat(max(1, 50 // steps + 1))[:50])
    out = {
        "what": "physics",
        "batch": batch,
        "seconds": seconds,
        "per_s": per_s,
        "compile_s": compile_s,
        "devices": [str(d) for d in jax.devices()],
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "peer": "mujoco-catheter-capsule-chain",
        "peer_per_s": peer["peer_per_s"],
        "ratio": per_s / peer["peer_per_s"],
        "airway": name,
        "elements": [cfg.n_sheath, cfg.n_endo],
        "steps": steps,
        "warmup_steps": warmup,
        "in_contact_fraction": in_contact,
        "stalled_fraction": float(jnp.mean(states.stalled)),
        "mean_iterations": float(jnp.mean(states.iterations)),
        "converged_fraction": float(jnp.mean(jnp.stack(conv))),
        "jax_stepping": "jit(vmap(step)) per env step; Newton to tolerance with the "
                        "actuator stall search, <= max_iters iterations in all, the "
                        "unfinished robots compacted after 4, 8 and 12; "
                        "wall from the baked ContactField",
        "peer_stepping": f"1 thread; per action mj_step x {peer['peer_substeps']} (1 ms, "
                         "implicitfast) to rest",
        "peer_max_qvel_after_step": peer["peer_max_qvel_after_step"],
    }
    if stage_us is not None:
        out["stages_us_per_robot"] = stage_us
    return out
