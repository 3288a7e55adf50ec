"""DQNN (agents/dqn.py): the replay ring, the double-DQN target by hand, learning the
toy corridor, the save/load round trip, and its checks of bad settings."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from corridor import SIZE, Corridor

from jaxbroncho.agents import dqn
from jaxbroncho.env.wrappers import CachedAutoReset


def test_replay_is_a_ring():
    r = dqn.Replay.empty(5, (1,))
    for start in (0, 3):
        a = jnp.arange(start, start + 3)
        f = a.astype(jnp.uint8)[:, None]
        r = r.add(f, f, a, a.astype(jnp.float32), jnp.zeros(3))
    # Six stored in a ring of five: the first (0) was overwritten by the last (5).
    assert int(r.size) == 5 and int(r.ptr) == 1
    np.testing.assert_array_equal(np.asarray(r.action), [5, 1, 2, 3, 4])


def test_td_target_by_hand():
    class Fixed:  # Q-values by hand: params select a table, frames a row.
        @staticmethod
        def apply(params, frames):
            return params[frames[:, 0]]

    online = jnp.array([[1.0, 2.0, 0, 0, 0, 0], [0.0, 5.0, 3.0, 0, 0, 0]])
    target = jnp.array([[0.0, 0, 0, 0, 0, 0], [7.0, 11.0, 13.0, 0, 0, 0]])
    batch = {"frames": jnp.array([[0]]), "next_frames": jnp.array([[1]]),
             "action": jnp.array([1]), "reward": jnp.array([0.5]),
             "terminal": jnp.array([0.0])}
    # Q(s, 1) = 2; double DQN: argmax of the online net at s' is action 1, valued by the
    # target net at 11, so y = 0.5 + 0.9 * 11 = 10.4 and the Huber loss is 8.4 - 0.5.
    loss = dqn.td_loss(Fixed, online, target, batch, 0.9)
    assert float(loss) == pytest.approx(10.4 - 2.0 - 0.5, rel=1e-5)
    terminal = dict(batch, terminal=jnp.array([1.0]))
    # Terminal: y = r = 0.5, an error of 1.5, Huber 1.5 - 0.5.
    assert float(dqn.td_loss(Fixed, online, target, terminal, 0.9)) == pytest.approx(1.0)


def test_dqnn_learns_the_corridor(tmp_path):
    cfg = dqn.DQNConfig(num_envs=8, total_env_steps=8 * 800, buffer=4000, batch=32,
                        learn_start=200, lr=1e-3, eps_steps=2000, target_every=50,
                        refresh_every=16, channels=(8, 8), hidden=32)
    rows = []
    params, curve = dqn.train_dqn(CachedAutoReset(Corridor()), cfg, seed=0, progress=False,
                                  log=rows.append)
    assert rows and curve[-1]["env_steps"] == cfg.iterations * cfg.num_envs
    net = dqn.QNetwork(cfg.channels, cfg.hidden)
    # The greedy policy walks the corridor to its end (action 0: forward).
    env = Corridor()
    s = env.reset(None)
    for _ in range(4):
        a = int(jnp.argmax(net.apply(params, s.obs["pixels/frames"][None])[0]))
        s = env.step(s, jnp.int32(a))
    assert float(s.metrics["episode/success"]) == 1.0
    rates = [r["success_rate"] for r in curve if r["success_rate"] is not None]
    # Epsilon-greedy from a uniform start: about a third of the first episodes get
    # there by chance (6 actions, 16 steps, 4 forward needed); the last ones all do.
    assert np.mean(rates[:2]) < 0.6 and np.mean(rates[-3:]) > 0.8, curve
    # The saved network is the trained one.
    dqn.save(tmp_path, params, cfg, {"task": "corridor"})
    _, loaded, cfg2, meta = dqn.load(tmp_path, (3, SIZE, SIZE, 3))
    assert cfg2 == cfg and meta["task"] == "corridor"
    assert all(jax.tree.leaves(jax.tree.map(np.array_equal, loaded, params)))


def test_bad_settings_and_missing_runs(tmp_path):
    with pytest.raises(ValueError, match=r"DQNConfig\.eps_end"):
        dqn.DQNConfig(eps_end=2.0)
    with pytest.raises(ValueError, match=r"DQNConfig\.batch"):
        dqn.DQNConfig(buffer=100, batch=500)
    with pytest.raises(ValueError, match="no DQNN run"):
        dqn.load(tmp_path, (3, SIZE, SIZE, 3))


def test_evaluate_refuses_a_folder_without_a_dqnn_run(tmp_path):
    from jaxbroncho import evaluate

    with pytest.raises(SystemExit, match="needs a run folder"):
        evaluate.main(["--method", "dqnn"])
    with pytest.raises(SystemExit, match="holds no DQNN run"):
        evaluate.main(["--method", "dqnn", str(tmp_path)])
    with pytest.raises(SystemExit, match="takes no run folder"):
        evaluate.main(["--method", "aea", str(tmp_path)])
