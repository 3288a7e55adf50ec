"""Drive the robot by hand in the browser: ``python -m jaxbroncho.viewer``.

``session`` owns the simulation side (one env, its episode history, undo,
recording, playback), ``recording`` the recorded-episode file (the Stage I
dataset format plus actions and backbones), ``app`` the viser scene and GUI,
``server`` the command line and ``bench`` the latency figure. It sits on top
of the env (airways -> physics -> render -> env -> viewer) and reads the
agents' dataset format; nothing below imports it.
"""

from jaxbroncho.viewer.recording import Recording, RecordingError, stage1_dataset
from jaxbroncho.viewer.session import EpisodeOver, Session, View

__all__ = ["EpisodeOver", "Recording", "RecordingError", "Session", "View", "stage1_dataset"]
