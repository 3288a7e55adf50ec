"""The recording file and the Stage I builder's use of it, on synthetic episodes (no env)."""

import json
import zipfile

import numpy as np
import pytest

from jaxbroncho.agents.data import Dataset
from jaxbroncho.viewer.recording import FORMAT, Recording, RecordingError, stage1_dataset

META = {"case": "default", "task": "UL5", "image_size": 4, "n_backbone": 3,
        "proprio_scale": 0.1, "n_sheath": 2, "n_endo": 1}


def fake(n: int, fill: int = 1) -> Recording:
    rng = np.random.default_rng(fill)
    return Recording(
        frames=np.full((n, 3, 4, 4, 3), fill, np.uint8),
        next_frame=np.full((n, 4, 4, 3), fill, np.uint8),
        proprio=rng.normal(size=(n, 9)).astype(np.float32),
        actions=rng.integers(0, 12, n).astype(np.int32),
        backbone=rng.normal(size=(n + 1, 4, 3)).astype(np.float32),
        reward=np.zeros(n, np.float32),
        reset_key=np.array([0, 7], np.uint32),
        meta=dict(META),
    )


def test_save_and_load_round_trip(tmp_path):
    rec = fake(5)
    path = rec.save(tmp_path / "sub" / "ep.npz")
    back = Recording.load(path)
    for k in ("frames", "next_frame", "proprio", "actions", "backbone", "reward", "reset_key"):
        assert np.array_equal(getattr(back, k), getattr(rec, k))
    assert back.meta == META
    assert not list(path.parent.glob("*.tmp*"))
    assert Dataset.load(path).size == 5


def _one_line(err):
    assert "\n" not in str(err.value)
    return str(err.value)


def test_not_a_recording_says_so_in_one_line(tmp_path):
    missing = tmp_path / "nope.npz"
    with pytest.raises(RecordingError, match="no such file") as err:
        Recording.load(missing)
    _one_line(err)
    text = tmp_path / "notes.npz"
    text.write_text("hello, not a zip")
    with pytest.raises(RecordingError, match="is not a jaxbroncho recording") as err:
        Recording.load(text)
    assert "notes.npz" in _one_line(err)
    # A Stage I dataset is not a recording: it has no actions to replay.
    data = tmp_path / "dataset.npz"
    Dataset(frames=np.zeros((2, 3, 4, 4, 3), np.uint8), next_frame=np.zeros((2, 4, 4, 3), np.uint8),
            proprio=np.zeros((2, 9), np.float32)).save(data)
    with pytest.raises(RecordingError, match="it has no actions, backbone") as err:
        Recording.load(data)
    _one_line(err)
    # A truncated file.
    good = fake(3).save(tmp_path / "good.npz")
    cut = tmp_path / "cut.npz"
    cut.write_bytes(good.read_bytes()[:200])
    with pytest.raises(RecordingError, match="not a jaxbroncho recording") as err:
        Recording.load(cut)
    _one_line(err)


def _rewrite(path, out, **changes):
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    arrays.update(changes)
    np.savez(out, **arrays)
    return out


def test_a_damaged_recording_is_refused(tmp_path):
    good = fake(3).save(tmp_path / "good.npz")
    cases = {
        "format": dict(meta=np.asarray(json.dumps({**META, "format": "other/2"}))),
        "actions is int64": dict(actions=np.zeros(3, np.int64)),
        "backbone is float32\\[3, 4, 3\\]": dict(backbone=np.zeros((3, 4, 3), np.float32)),
        "actions=.* must be ints in ": dict(actions=np.array([0, 12, 1], np.int32)),
        "meta lacks task": dict(meta=np.asarray(json.dumps(
            {k: v for k, v in {**META, "format": FORMAT}.items() if k != "task"}))),
        "non-finite": dict(proprio=np.full((3, 9), np.nan, np.float32)),
    }
    for i, (message, change) in enumerate(cases.items()):
        bad = _rewrite(good, tmp_path / f"bad{i}.npz", **change)
        with pytest.raises(RecordingError, match=message) as err:
            Recording.load(bad)
        _one_line(err)
    assert zipfile.is_zipfile(good)


def test_stage1_takes_the_recordings_first_then_tops_up():
    recs = [fake(3, fill=1), fake(4, fill=2)]
    asked = []

    def collect_rest(k):
        asked.append(k)
        return Dataset(frames=np.full((k, 3, 4, 4, 3), 9, np.uint8),
                       next_frame=np.full((k, 4, 4, 3), 9, np.uint8),
                       proprio=np.zeros((k, 9), np.float32))

    data = stage1_dataset(recs, 10, collect_rest)
    assert asked == [3] and data.size == 10
    assert data.frames[:3].max() == 1 and data.frames[3:7].min() == 2 and data.frames[7:].min() == 9
    assert np.array_equal(data.proprio[:3], recs[0].proprio)
    # More recorded than wanted: the first ones, nothing collected.
    few = stage1_dataset(recs, 5, collect_rest)
    assert few.size == 5 and asked == [3] and few.frames[4].min() == 2
    with pytest.raises(RecordingError, match="3 recorded samples, 8 wanted"):
        stage1_dataset(recs[:1], 8)
    with pytest.raises(ValueError, match="samples must be a positive int"):
        stage1_dataset(recs, 0)


def test_stage1_refuses_recordings_of_another_size():
    small = fake(2)
    big = Recording(**{**small.__dict__, "proprio": np.zeros((2, 12), np.float32)})
    with pytest.raises(RecordingError, match="different sizes"):
        stage1_dataset([small, big], 4)

    def other(k):
        return Dataset(frames=np.zeros((k, 3, 8, 8, 3), np.uint8),
                       next_frame=np.zeros((k, 8, 8, 3), np.uint8),
                       proprio=np.zeros((k, 9), np.float32))

    with pytest.raises(RecordingError, match="differ in size"):
        stage1_dataset([small], 4, other)
