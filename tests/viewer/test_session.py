"""The session without a browser: actions, undo, branching, tasks, recording, playback."""

import jax
import numpy as np
import pytest

from jaxbroncho.agents.data import Dataset
from jaxbroncho.viewer import EpisodeOver, Recording, RecordingError
from jaxbroncho.viewer.record import record_policy


def _nodes(state):
    return np.asarray(state.pipeline_state.robot.nodes)


def test_an_action_moves_the_robot(session):
    before = session.state
    session.act(0)  # sheath insert: +3 mm of insertion
    after = session.state
    ins = lambda s: float(s.pipeline_state.robot.actuation.insertion)  # noqa: E731
    assert ins(after) == pytest.approx(ins(before) + 3e-3, abs=1e-6)
    assert int(after.pipeline_state.steps) == 1
    tip_move = np.linalg.norm(_nodes(after)[-1] - _nodes(before)[-1])
    assert 1e-3 < tip_move < 5e-3
    session.act(6)  # endoscope extend: only the nodes beyond the sheath move out
    v = session.view()
    assert v.sheath.shape == (11, 3) and v.endo.shape == (5, 3)
    assert np.allclose(v.sheath[-1], v.endo[0])
    assert session.actions == [0, 6] and len(session.states) == 3


def test_undo_restores_the_state_and_stops_at_the_start(session):
    session.act(0)
    mid = session.state
    session.act(2)
    session.undo()
    assert session.state is mid and session.actions == [0]
    assert np.array_equal(_nodes(session.state), _nodes(mid))
    session.undo()
    with pytest.raises(ValueError, match="nothing to undo"):
        session.undo()


@pytest.mark.parametrize("bad", [-1, 12, 1.5, True, "3", None])
def test_a_bad_action_is_refused_and_changes_nothing(session, bad):
    with pytest.raises(ValueError, match=r"action=.* must be a scalar int in \[0, 12\)"):
        session.act(bad)
    assert session.cursor == 0 and session.actions == []


def test_driving_on_from_a_past_step_branches_there(session):
    for a in (0, 0, 2):
        session.act(a)
    kept = session.states[1]
    session.seek(1)
    session.act(4)
    assert session.actions == [0, 4] and session.states[1] is kept and session.cursor == 2
    with pytest.raises(ValueError, match="not in"):
        session.seek(7)


def test_the_episode_ends_and_then_refuses_actions_until_undone(session):
    n = session.env.config.max_actions
    for _ in range(n):
        if session.done:
            break
        session.act(1)  # retract against the limit: a clipped no-op, until the time limit
    assert session.done and session.exit_name in ("max_actions", "distance", "force", "angle")
    with pytest.raises(EpisodeOver, match="reset or undo"):
        session.act(0)
    session.undo()
    session.act(0)


def test_a_task_switch_moves_the_target_without_compiling_again(session):
    target = session.view().target
    compiled = session._step._cache_size()
    session.set_task("LLL:3")
    assert session.task == "LLL:3" and session.cursor == 0
    assert np.linalg.norm(session.view().target - target) > 0.02
    session.act(0)
    assert session._step._cache_size() == compiled


@pytest.mark.parametrize("task, message", [
    ("XYZ:3", "lobe 'XYZ' unknown"),
    ("LUL:9", "generation"),
    ("", "task must be a name"),
])
def test_a_bad_task_is_one_line_and_changes_nothing(session, task, message):
    session.act(0)
    with pytest.raises(ValueError, match=message) as err:
        session.set_task(task)
    assert "\n" not in str(err.value)
    assert session.task == "LUL:4" and session.actions == [0]


def test_a_recording_is_a_stage1_dataset_and_replays_exactly(session, tmp_path):
    for a in (0, 0, 2, 6, 6, 8):
        session.act(a)
    rec = session.recording()
    path = rec.save(tmp_path / "ep")
    assert path.name == "ep.npz"
    # The Stage I builder's own loader reads it as it is.
    data = Dataset.load(path)
    obs = session.env.observation_size
    assert data.frames.shape == (6, *obs["pixels/frames"]) and data.frames.dtype == np.uint8
    assert data.next_frame.shape == (6, *obs["pixels/frames"][1:])
    assert data.proprio.shape == (6, *obs["proprio"]) and data.proprio.dtype == np.float32
    # Sample t is the observation before step t and the frame that step made.
    for t in range(5):
        assert np.array_equal(data.next_frame[t], data.frames[t + 1][2])
        assert np.array_equal(data.frames[t + 1][:2], data.frames[t][1:])
    assert np.array_equal(data.proprio[3], np.asarray(session.states[3].obs["proprio"]))
    back = Recording.load(path)
    assert back.actions.tolist() == [0, 0, 2, 6, 6, 8] and back.meta["task"] == "LUL:4"
    end = _nodes(session.state)
    session.reset(5)
    session.play(back)
    assert session.cursor == 0 and len(session.states) == 7
    assert session.replay_error < 1e-7
    assert np.array_equal(_nodes(session.states[-1]), end)


def test_playback_refuses_a_recording_of_other_settings(session):
    session.act(0)
    rec = session.recording()
    other = Recording(**{**rec.__dict__, "meta": {**rec.meta, "case": "case2", "n_endo": 8}})
    with pytest.raises(RecordingError, match="recorded with case 'case2'.*n_endo 8 \\(here 4\\)"):
        session.play(other)
    assert session.actions == [0]


def test_a_policy_episode_is_recorded_and_plays_back(session):
    rec = record_policy(session, "random", seed=3, max_steps=5)
    assert rec.size == 5 and rec.meta["source"] == "random"
    session.reset(0)
    session.play(rec)
    assert session.replay_error < 1e-7 and session.source == "random"
    with pytest.raises(ValueError, match="unknown policy"):
        record_policy(session, "genius")


def test_reset_seeds_differ_and_repeat(session):
    a = _nodes(session.state)
    session.reset(1)
    b = _nodes(session.state)
    session.reset(0)
    assert not np.array_equal(a, b) and np.array_equal(a, _nodes(session.state))
    session.reset()
    assert session.seed == 1
    with pytest.raises(ValueError, match="seed"):
        session.reset(-2)
    assert jax.numpy.asarray(session.key).dtype == np.uint32
