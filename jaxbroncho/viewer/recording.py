"""Recorded episodes: a hand-driven (or scripted) episode in the Stage I dataset format.

A recording is one ``.npz`` file. Its first three arrays are exactly those of
``agents.data.Dataset`` (``Dataset.load`` reads a recording as it is), one
sample per step taken:

  frames      (N, 3, H, W, 3) uint8: I_{t-2}, I_{t-1}, I_t before step t
  next_frame  (N, H, W, 3) uint8: I_{t+1}, the frame step t rendered
  proprio     (N, 3 n) float32: the observation's backbone before step t,
              (B - entry) / proprio_scale (``docs/env.md``)

and the rest say how the episode was made, so that it can be played back:

  actions     (N,) int32 in [0, 12): the action of each step, as given (before
              the env's convenience prior, which the replay applies again)
  backbone    (N + 1, nodes, 3) float32, metres, world: the robot's physics
              nodes before each step and after the last, entry to tip
  reward      (N,) float32: the env's reward of each step
  reset_key   (2,) uint32: the PRNG key of the episode's reset
  meta        () str: JSON, ``format`` = ``FORMAT`` and the settings that
              the replay needs to match (case, task, image size, backbone
              points, proprio scale, robot discretisation), the exit reason
              and the source (``hand`` or a policy name)

The physics is deterministic, so ``reset_key`` and ``actions`` reproduce the
episode; ``backbone`` lets the replay check that it did.

The Stage I builder takes recorded samples through ``stage1_dataset``: all of
them, in file order, up to the dataset's ``samples``; the scripted explorer
collects only the rest. This module knows the env and the dataset format and
nothing of the browser.
"""

from __future__ import annotations

import json
import zipfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from jaxbroncho import physics
from jaxbroncho.agents.data import Dataset

FORMAT = "jaxbroncho-recording/1"
ARRAYS = ("frames", "next_frame", "proprio", "actions", "backbone", "reward", "reset_key")
# Settings a replay or the Stage I builder must share with the recording.
MATCH = ("case", "image_size", "n_backbone", "proprio_scale", "n_sheath", "n_endo")


class RecordingError(ValueError):
    """A file that is not a usable recording; the message is one line naming it."""


@dataclass(frozen=True)
class Recording:
    """One episode (see the module docstring for every array's shape and units)."""

    frames: np.ndarray
    next_frame: np.ndarray
    proprio: np.ndarray
    actions: np.ndarray
    backbone: np.ndarray
    reward: np.ndarray
    reset_key: np.ndarray
    meta: dict = field(default_factory=dict)

    @property
    def size(self) -> int:
        """Steps recorded (= Stage I samples)."""
        return int(self.actions.shape[0])

    def dataset(self) -> Dataset:
        """The recording's Stage I samples (frames, next frames, backbones)."""
        return Dataset(frames=self.frames, next_frame=self.next_frame, proprio=self.proprio)

    def save(self, path: str | Path) -> Path:
        """Write the recording as ``path`` (``.npz`` added if missing); returns the path."""
        path = Path(path)
        if path.suffix != ".npz":
            path = path.with_name(path.name + ".npz")
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp.npz")
        np.savez_compressed(tmp, **{k: getattr(self, k) for k in ARRAYS},
                            meta=np.asarray(json.dumps({"format": FORMAT, **self.meta})))
        tmp.replace(path)  # atomic: a failed save never leaves half a file
        return path

    @staticmethod
    def load(path: str | Path) -> Recording:
        """Read and check a recording; ``RecordingError`` (one line) if it is not one."""
        path = Path(path)
        name = str(path)
        if not path.is_file():
            raise RecordingError(f"recording {name!r}: no such file")
        try:
            with np.load(path, allow_pickle=False) as z:
                missing = [k for k in (*ARRAYS, "meta") if k not in z.files]
                if missing:
                    raise RecordingError(
                        f"{name!r} is not a jaxbroncho recording: it has no {', '.join(missing)}")
                arrays = {k: z[k] for k in ARRAYS}
                meta = json.loads(str(z["meta"]))
        except RecordingError:
            raise
        except (OSError, ValueError, EOFError, zipfile.BadZipFile, KeyError) as err:
            raise RecordingError(f"{name!r} is not a jaxbroncho recording (an .npz file): "
                                 f"{type(err).__name__}") from None
        if not isinstance(meta, dict) or meta.get("format") != FORMAT:
            got = meta.get("format") if isinstance(meta, dict) else None
            raise RecordingError(f"{name!r}: format {got!r}, expected {FORMAT!r}")
        rec = Recording(**arrays, meta={k: v for k, v in meta.items() if k != "format"})
        rec.check(name)
        return rec

    def check(self, name: str = "recording") -> None:
        """``RecordingError`` unless the arrays' shapes, dtypes and values agree."""
        n = self.size
        want = {
            "frames": (np.uint8, 5, n), "next_frame": (np.uint8, 4, n),
            "proprio": (np.float32, 2, n), "actions": (np.int32, 1, n),
            "backbone": (np.float32, 3, n + 1), "reward": (np.float32, 1, n),
            "reset_key": (np.uint32, 1, 2),
        }
        for k, (dtype, ndim, rows) in want.items():
            a = getattr(self, k)
            if a.dtype != dtype or a.ndim != ndim or a.shape[0] != rows:
                raise RecordingError(
                    f"{name!r}: {k} is {a.dtype}{list(a.shape)}, expected {np.dtype(dtype)} "
                    f"with {ndim} axes and {rows} rows")
        if self.frames.shape[1] != 3 or self.frames.shape[2:] != self.next_frame.shape[1:]:
            raise RecordingError(f"{name!r}: frames {list(self.frames.shape)} and next_frame "
                                 f"{list(self.next_frame.shape)} do not match")
        try:
            physics.check_actions(self.actions)
        except ValueError as err:
            raise RecordingError(f"{name!r}: {err}") from None
        if not np.all(np.isfinite(self.backbone)) or not np.all(np.isfinite(self.proprio)):
            raise RecordingError(f"{name!r}: non-finite backbone or proprio values")
        missing = [k for k in (*MATCH, "task") if k not in self.meta]
        if missing:
            raise RecordingError(f"{name!r}: meta lacks {', '.join(missing)}")


def env_meta(env) -> dict:
    """The settings of ``env`` that a recording made in it carries (``MATCH``)."""
    return {
        "case": env.airway.config.name,
        "image_size": int(env.camera.height),
        "n_backbone": int(env.config.n_backbone),
        "proprio_scale": float(env.config.proprio_scale),
        "n_sheath": int(env.model.n_sheath),
        "n_endo": int(env.model.n_endo),
    }


def mismatch(meta: dict, env) -> str | None:
    """None if a recording with ``meta`` fits ``env``, else a one-line reason."""
    have = env_meta(env)
    bad = [f"{k} {meta.get(k)!r} (here {have[k]!r})" for k in MATCH if meta.get(k) != have[k]]
    return "recorded with " + ", ".join(bad) if bad else None


def load_recordings(paths: Sequence[str | Path], env=None) -> list[Recording]:
    """Load several recordings; with ``env``, each must fit it (``RecordingError``)."""
    out = []
    for p in paths:
        rec = Recording.load(p)
        why = mismatch(rec.meta, env) if env is not None else None
        if why:
            raise RecordingError(f"{str(p)!r}: {why}")
        out.append(rec)
    return out


def stage1_dataset(recordings: Sequence[Recording], samples: int,
                   collect_rest: Callable[[int], Dataset] | None = None) -> Dataset:
    """A Stage I dataset of ``samples`` samples that starts with the recorded ones.

    Takes every recorded step, in order, up to ``samples`` (the paper's Stage
    I data were driven by hand; ours are topped up by the explorer), then
    ``collect_rest(k)`` for the k samples still missing (``agents.data.collect``
    with its count set to k). Without ``collect_rest`` the recordings must
    hold at least ``samples`` steps.

    Returns:
      ``Dataset`` with frames (samples, 3, H, W, 3) uint8, next_frame
      (samples, H, W, 3) uint8, proprio (samples, 3 n) float32.
    """
    if not isinstance(samples, int) or isinstance(samples, bool) or samples < 1:
        raise ValueError(f"stage1_dataset: samples must be a positive int, got {samples!r}")
    shapes = {(r.frames.shape[1:], r.proprio.shape[1:]) for r in recordings if r.size}
    if len(shapes) > 1:
        raise RecordingError(f"stage1_dataset: recordings of different sizes {sorted(shapes)}")
    parts = [r.dataset() for r in recordings if r.size]
    have = sum(p.size for p in parts)
    rest = max(0, samples - have)
    if rest:
        if collect_rest is None:
            raise RecordingError(
                f"stage1_dataset: {have} recorded samples, {samples} wanted, nothing to top up")
        extra = collect_rest(rest)
        if extra.size != rest:
            raise ValueError(f"stage1_dataset: collect_rest({rest}) gave {extra.size} samples")
        if parts and (extra.frames.shape[1:], extra.proprio.shape[1:]) != shapes.pop():
            raise RecordingError("stage1_dataset: the recordings' frames or backbones differ in "
                                 "size from the environment's")
        parts.append(extra)

    def cat(name):
        return np.concatenate([getattr(p, name) for p in parts])[:samples]

    return Dataset(frames=cat("frames"), next_frame=cat("next_frame"),
                   proprio=cat("proprio").astype(np.float32))
