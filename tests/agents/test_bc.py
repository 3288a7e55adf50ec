"""The behaviour-cloning warm start (``agents.bc``, ``data.returns_to_go``)."""

import jax
import numpy as np
import pytest

from jaxbroncho.agents.bc import demo_arrays, fit_heads
from jaxbroncho.agents.data import Demos, returns_to_go


def test_returns_to_go_by_hand():
    # Two episodes: the first ends after step 1 (its reward at step 2 is not
    # its own), the second runs all three steps.
    reward = np.array([[1.0, 2.0], [3.0, 0.0], [5.0, 4.0]])
    live = np.array([[True, True], [True, True], [False, True]])
    g = 0.5
    got = returns_to_go(reward, live, g)
    want = np.array([[1 + g * 3, 2 + g * 0 + g * g * 4], [3.0, 0 + g * 4], [0.0, 4.0]])
    np.testing.assert_allclose(got, want)


def test_fit_heads_clones_the_actions_and_leaves_the_encoder(tiny_run, pretrained):
    params, norm, _ = pretrained
    run = tiny_run
    n = run.cfg.ppo.num_envs
    # The run's own compiled batched reset (shared with the PPO tests).
    state = run._jit("reset", lambda: run.wrapper().reset)(
        jax.random.split(jax.random.PRNGKey(3), n))
    obs = {k: np.repeat(np.asarray(v), 8, axis=0) for k, v in state.obs.items()}
    m = obs["action_mask"].shape[0]
    action = np.zeros(m, np.int32)  # every step: sheath insertion
    obs["action_mask"][0, 5] = False
    action[0] = 5  # a demonstrated action the mask rules out: left out
    demos = Demos(obs=obs, action=action, ret=np.full(m, 5.0, np.float32))
    data = demo_arrays(run.agent, params, norm, demos)
    assert data["dropped"] == 1 and data["action"].shape == (m - 1,)
    fitted, stats = fit_heads(run.agent, params, data, epochs=60, batch=8, lr=3e-3,
                              c1=0.5, key=jax.random.PRNGKey(0), progress=False)
    assert stats["samples"] == m - 1 and stats["dropped"] == 1
    assert stats["ce_before"] > 2.0  # near uniform over the allowed actions
    assert stats["ce"] < 0.1 and stats["accuracy"] == 1.0
    assert stats["value_loss"] < 0.1 * stats["value_loss_before"]
    same = jax.tree.map(lambda a, b: bool(np.array_equal(a, b)),
                        params["params"]["encoder"], fitted["params"]["encoder"])
    assert all(jax.tree.leaves(same))
    moved = jax.tree.map(lambda a, b: bool(np.array_equal(a, b)),
                         params["params"]["actor"], fitted["params"]["actor"])
    assert not all(jax.tree.leaves(moved))


def test_demos_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    obs = {"pixels/frames": rng.integers(0, 255, (5, 3, 4, 4, 3), dtype=np.uint8),
           "proprio": rng.normal(size=(5, 6)).astype(np.float32),
           "action_mask": rng.random((5, 12)) > 0.2}
    demos = Demos(obs=obs, action=np.arange(5, dtype=np.int32),
                  ret=rng.normal(size=5).astype(np.float32))
    demos.save(tmp_path / "demos.npz")
    back = Demos.load(tmp_path / "demos.npz")
    assert set(back.obs) == set(obs) and back.size == 5
    for k in obs:
        assert back.obs[k].dtype == obs[k].dtype
        np.testing.assert_array_equal(back.obs[k], obs[k])
    np.testing.assert_array_equal(back.action, demos.action)
    np.testing.assert_array_equal(back.ret, demos.ret)


def test_no_demonstrations_is_a_clear_error(tiny_run, pretrained):
    """No successful explorer episode leaves no demonstrations: an error that says
    so (and what to do) before any encoder pass, not an empty fit."""
    params, norm, _ = pretrained
    empty = Demos(obs={"action_mask": np.zeros((0, 12), bool)}, action=np.zeros(0, np.int32),
                  ret=np.zeros(0, np.float32))
    with pytest.raises(ValueError, match="no demonstrations.*--bc-warm-start"):
        demo_arrays(tiny_run.agent, params, norm, empty)
