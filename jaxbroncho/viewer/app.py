"""The browser viewer: a viser scene and GUI over a ``Session``.

Draws the airway wall (semi-transparent marching-cubes mesh of the baked
SDF), the task's reference path and target, the robot's backbone (sheath and
endoscope in two colours, the wall contacts as red points), the endoscope
camera as a frustum at the tip holding its latest frame, and the metrics;
its GUI drives the session: the 12 actions (buttons and keys), undo, reset,
the task, saving a recording and playing one back.

Every control is a method that returns a one-line status (``press``,
``undo``, ``reset``, ``choose_task``, ``save``, ``load``, ``seek``), which the
GUI's callbacks call and the tests call without a browser. Knows the session
and viser; the simulation itself is the session's.
"""

from __future__ import annotations

import hashlib
import json
import threading
import time
import traceback

import numpy as np

from jaxbroncho.airways import NAMED_TASKS
from jaxbroncho.physics import ACTION_NAMES
from jaxbroncho.viewer.recording import Recording
from jaxbroncho.viewer.session import Session, View

# Keys of the 12 actions: the sheath on i/k (insert/retract), j/l (bend x -/+),
# u/o (bend y +/-); the endoscope on the same keys with Shift. W, A, S, D, Q, E
# and the arrows stay viser's camera keys.
ACTION_KEYS = ("i", "k", "l", "j", "u", "o", "I", "K", "L", "J", "U", "O")
UNDO_KEY = "z"
SHEATH_RGB = (40, 90, 220)
ENDO_RGB = (240, 150, 20)
WALL_RGB = (235, 160, 150)
PATH_RGB = (30, 160, 70)
TARGET_RGB = (220, 30, 60)
CONTACT_RGB = (230, 20, 20)
FRAME_ZOOM = 4  # the camera frame is shown at 4x its size (nearest neighbour)
PLAY_FPS = 10.0


def action_label(action: int) -> str:
    """The GUI button of ``action`` (a key binding clicks the button of this label)."""
    tube, _, what = ACTION_NAMES[action].partition("_")
    what = what.replace("_pos", " +").replace("_neg", " -").replace("_", " ")
    return f"{'Sheath' if tube == 'sheath' else 'Endoscope'} {what} [{ACTION_KEYS[action]}]"


UNDO_LABEL = f"Undo [{UNDO_KEY}]"


def key_bindings() -> dict[str, str]:
    """Key (``KeyboardEvent.key``) -> the label of the button it clicks."""
    keys = {k: action_label(a) for a, k in enumerate(ACTION_KEYS)}
    keys[UNDO_KEY] = UNDO_LABEL
    return keys


def key_script() -> str:
    """The page's key handler (JavaScript): a bound key clicks its button, so a key
    and a click take the same path to the server. Keys typed into a text field,
    auto-repeats and Ctrl/Alt/Meta chords are left alone."""
    return (
        "(() => {\n"
        "  if (window.__jaxbronchoKeys) return;\n"
        "  window.__jaxbronchoKeys = true;\n"
        f"  const labels = {json.dumps(key_bindings())};\n"
        "  document.addEventListener('keydown', (e) => {\n"
        "    const t = e.target;\n"
        "    if (e.repeat || e.ctrlKey || e.altKey || e.metaKey) return;\n"
        "    if (t && (t.isContentEditable || ['INPUT', 'TEXTAREA', 'SELECT']"
        ".includes(t.tagName))) return;\n"
        "    const label = labels[e.key];\n"
        "    if (!label) return;\n"
        "    for (const b of document.querySelectorAll('button')) {\n"
        "      if (b.textContent.trim() === label) { e.preventDefault(); b.click(); return; }\n"
        "    }\n"
        "  });\n"
        "})();\n"
    )


def surface_mesh(airway, factor: int = 4, progress: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """The airway wall for drawing: vertices (V, 3) float32 m (airway frame) and faces
    (F, 3) int32, marching cubes at ``factor`` x the grid's fine spacing (4: 1 mm at
    the default 0.25 mm), cached beside the baked grid."""
    from jaxbroncho.airways.airway import cache_dir

    blob = json.dumps({"config": repr(airway.config), "factor": factor, "v": 1})
    digest = hashlib.sha1(blob.encode()).hexdigest()[:12]
    path = cache_dir() / f"{airway.config.name}-mesh-{digest}.npz"
    try:
        with np.load(path) as z:
            return z["vertices"], z["faces"]
    except (OSError, ValueError, KeyError):
        pass
    mesh = airway.mesh(factor=factor, progress=progress)
    v, f = np.asarray(mesh.vertices, np.float32), np.asarray(mesh.faces, np.int32)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".tmp.npz")
    np.savez(tmp, vertices=v, faces=f)
    tmp.replace(path)
    return v, f


def _polyline_segments(points: np.ndarray) -> np.ndarray:
    """(P, 3) polyline -> (P - 1, 2, 3) segments."""
    return np.stack([points[:-1], points[1:]], axis=1)


def _wxyz(rotation: np.ndarray) -> np.ndarray:
    import viser.transforms as vtf

    return vtf.SO3.from_matrix(rotation).wxyz


class ViewerApp:
    """The scene and GUI of one ``Session`` on a ``viser.ViserServer``.

    Args:
      server: a started viser server.
      session: the session it drives.
      wall: (vertices (V, 3) m, faces (F, 3)) of the airway wall, or None.
      recording: the default file of the Save and Load buttons.
    """

    def __init__(self, server, session: Session, wall=None, recording: str = "recording.npz"):
        self.server = server
        self.session = session
        self.status = "ready"
        self.latency_ms: float | None = None
        self._playing = threading.Event()
        env = session.env
        self._sheath_d = 2 * float(env.model.r_sheath)
        self._endo_d = 2 * float(env.model.r_endo)
        scene, gui = server.scene, server.gui
        scene.set_up_direction("+z")
        if wall is not None:
            v, f = wall
            scene.add_mesh_simple("/airway", np.asarray(v) + np.asarray(env.shifts[0]),
                                  np.asarray(f), color=WALL_RGB, opacity=0.25, side="double",
                                  cast_shadow=False, receive_shadow=False)
            lo, hi = np.min(v, 0), np.max(v, 0)
            centre, span = 0.5 * (lo + hi), float(np.max(hi - lo))
            server.initial_camera.look_at = tuple(centre)
            # A frontal view from -y, x to the right (as in env.video's picture).
            server.initial_camera.position = tuple(centre + np.array([0.0, -1.1 * span, 0.0]))
            server.initial_camera.up = (0.0, 0.0, 1.0)

        gui.configure_theme(control_width="medium", show_share_button=False)
        self.controls = {}
        with gui.add_folder("Endoscope camera"):
            self.camera_image = gui.add_image(self._zoom(session.view().frame), format="png")
        self.metrics_md = gui.add_markdown("")
        self.status_md = gui.add_markdown("")
        with gui.add_folder("Drive"):
            self.action_buttons = []
            for a in range(len(ACTION_NAMES)):
                b = gui.add_button(action_label(a), color="blue" if a < 6 else "orange")
                b.on_click(self._callback(lambda a=a: self.press(a)))
                self.action_buttons.append(b)
            self.undo_button = gui.add_button(UNDO_LABEL)
            self.undo_button.on_click(self._callback(self.undo))
        with gui.add_folder("Episode"):
            self.task_input = gui.add_dropdown(
                "Task", options=sorted({*NAMED_TASKS, session.task}), initial_value=session.task)
            self.task_input.on_update(self._callback(
                lambda: self.choose_task(self.task_input.value)))
            self.other_task = gui.add_text("Other task", initial_value="LUL:4",
                                           hint="LOBE:GEN[:RULE], e.g. RML:4:lateral")
            self.other_task_button = gui.add_button("Go to task")
            self.other_task_button.on_click(self._callback(
                lambda: self.choose_task(self.other_task.value)))
            self.seed_input = gui.add_number("Seed", initial_value=session.seed, min=0, step=1)
            self.reset_button = gui.add_button("Reset (seed)")
            self.reset_button.on_click(self._callback(
                lambda: self.reset(int(self.seed_input.value))))
            self.next_button = gui.add_button("Reset (next seed)")
            self.next_button.on_click(self._callback(self.reset))
        with gui.add_folder("Recording"):
            self.file_input = gui.add_text("File", initial_value=recording)
            self.save_button = gui.add_button("Save recording")
            self.save_button.on_click(self._callback(lambda: self.save(self.file_input.value)))
            self.load_button = gui.add_button("Load for playback")
            self.load_button.on_click(self._callback(lambda: self.load(self.file_input.value)))
            self.step_slider = gui.add_slider("Step", min=0, max=1, step=1, initial_value=0)
            self.step_slider.on_update(self._callback(
                lambda: self.seek(int(self.step_slider.value), from_slider=True)))
            self.play_button = gui.add_button("Play / pause")
            self.play_button.on_click(self._callback(self.toggle_play))
        self._run_javascript(key_script())
        self._draw_task()
        self.refresh()

    # -- controls (each returns its status line) --------------------------------
    def press(self, action: int) -> str:
        """Take ``action`` (0..11) and redraw; the status reports the time it took."""
        self._playing.clear()
        t0 = time.perf_counter()
        self.session.act(action)
        self.refresh()
        self.latency_ms = 1e3 * (time.perf_counter() - t0)
        m = self.session.view().metrics
        return self._say(f"{action_label(action).rpartition(' [')[0]}: step {m['steps']} in "
                         f"{self.latency_ms:.0f} ms")

    def undo(self) -> str:
        self._playing.clear()
        self.session.undo()
        self.refresh()
        return self._say(f"undone: back at step {self.session.cursor}")

    def reset(self, seed: int | None = None) -> str:
        self._playing.clear()
        self.session.reset(seed)
        self.seed_input.value = self.session.seed
        self.refresh()
        return self._say(f"reset: seed {self.session.seed}")

    def choose_task(self, task: str) -> str:
        self._playing.clear()
        if task == self.session.task:
            return self._say(f"task {task}")
        self.session.set_task(task)
        self._draw_task()
        self.refresh()
        return self._say(f"task {self.session.task}: reset with seed {self.session.seed}")

    def save(self, path: str) -> str:
        rec = self.session.recording()
        where = rec.save(path)
        return self._say(f"saved {rec.size} steps to {where}")

    def load(self, path: str) -> str:
        self._playing.clear()
        self._say(f"replaying {path} ...")
        rec = Recording.load(path)
        self.session.play(rec, repr(str(path)))
        self._draw_task()
        self.refresh()
        err = self.session.replay_error
        return self._say(f"loaded {rec.size} steps of {self.session.task} "
                         f"({rec.meta.get('source', 'hand')}); replay matches the file to "
                         f"{1e3 * err:.3f} mm; press Play")

    def seek(self, index: int, from_slider: bool = False) -> str:
        if index == self.session.cursor:
            return self.status
        if not from_slider:
            self._playing.clear()
        self.session.seek(index)
        self.refresh(slider=not from_slider)
        return self._say(f"step {index} of {len(self.session.states) - 1}")

    def toggle_play(self) -> str:
        """Start (or pause) playing the history from the cursor at ``PLAY_FPS``."""
        if self._playing.is_set():
            self._playing.clear()
            return self._say("paused")
        if self.session.cursor >= len(self.session.states) - 1:
            self.session.seek(0)
        self._playing.set()
        threading.Thread(target=self._play, daemon=True).start()
        return self._say("playing")

    def _play(self) -> None:
        while True:
            # The check and the move under the session's lock: a press that stops the
            # playback can then never be followed by a move of the cursor.
            with self.session.lock:
                i = self.session.cursor + 1
                if not self._playing.is_set() or i >= len(self.session.states):
                    break
                self.session.seek(i)
            self.refresh()
            time.sleep(1.0 / PLAY_FPS)
        self._playing.clear()

    # -- drawing ----------------------------------------------------------------------
    def refresh(self, slider: bool = True) -> View:
        """Redraw the robot, camera and metrics for the state at the cursor."""
        view = self.session.view()
        scene = self.server.scene
        with self.server.atomic():
            scene.add_line_segments("/robot/sheath", _polyline_segments(view.sheath),
                                    SHEATH_RGB, thickness=self._sheath_d)
            scene.add_line_segments("/robot/endoscope", _polyline_segments(view.endo),
                                    ENDO_RGB, thickness=self._endo_d)
            touch = view.contact_force > 1e-3
            pts = view.contact_points[touch] if touch.any() else view.tip[None]
            scene.add_point_cloud("/robot/contacts", pts.astype(np.float32), CONTACT_RGB,
                                  point_size=3e-3, point_shape="circle", visible=bool(touch.any()))
            fov = np.deg2rad(self.session.env.camera.fov_deg)
            h, w = view.frame.shape[:2]
            scene.add_camera_frustum("/robot/camera", fov=float(fov), aspect=w / h, scale=8e-3,
                                     thickness=4e-4, color=ENDO_RGB, image=view.frame,
                                     format="png", wxyz=_wxyz(view.tip_rotation),
                                     position=view.tip)
            self.camera_image.image = self._zoom(view.frame)
            self.metrics_md.content = self._metrics_table(view)
            n = len(self.session.states) - 1
            if slider:
                self.step_slider.max = max(n, 1)
                self.step_slider.value = self.session.cursor
        return view

    def _draw_task(self) -> None:
        s = self.session
        row = int(s.state.pipeline_state.task)
        n = int(s.path_branches[row])
        line = np.concatenate(list(np.asarray(s.tasks.lines[row, :n], np.float64)))
        self.server.scene.add_line_segments("/task/path", _polyline_segments(line), PATH_RGB,
                                            thickness=6e-4)
        target = s.targets[row]
        radius = float(s.env.config.success_radius)
        self.server.scene.add_icosphere("/task/target", radius=radius, color=TARGET_RGB,
                                        opacity=0.3, position=target, cast_shadow=False)
        self.server.scene.add_icosphere("/task/target/centre", radius=1.5e-3, color=TARGET_RGB)
        if self.task_input.value != s.task:
            if s.task not in self.task_input.options:
                self.task_input.options = sorted({*self.task_input.options, s.task})
            self.task_input.value = s.task

    def _metrics_table(self, view: View) -> str:
        m = view.metrics
        s = self.session
        state = "running" if m["exit"] == "running" else (
            "**success**" if m["success"] else f"ended: {m['exit']}")
        gen = int(s.path_branches[int(s.state.pipeline_state.task)]) - 1
        rows = [
            ("task", f"{s.task} (seed {s.seed}, {s.source})"),
            ("generation", f"{m['generation']} of {gen}"),
            ("distance to target", f"{1e3 * m['distance']:.1f} mm"),
            ("steps", f"{m['steps']} (showing {s.cursor} of {len(s.states) - 1})"),
            ("F max", f"{m['f_max']:.3f} N"),
            ("contact force", f"{m['force']:.3f} N"),
            ("reward", f"{m['reward']:+.3f}"),
            ("episode", state + ("" if m["converged"] else " (solve not converged)")),
        ]
        return "| | |\n|---|---|\n" + "\n".join(f"| {k} | {v} |" for k, v in rows)

    @staticmethod
    def _zoom(frame: np.ndarray) -> np.ndarray:
        return np.repeat(np.repeat(frame, FRAME_ZOOM, 0), FRAME_ZOOM, 1)

    # -- plumbing ------------------------------------------------------------------------
    def _say(self, text: str) -> str:
        self.status = text
        # Escaped so that the page shows the text as it is (paths hold underscores).
        self.status_md.content = "".join("\\" + c if c in "\\`*_[]<>#|" else c for c in text)
        return text

    def _callback(self, fn):
        """A GUI callback that runs ``fn`` and shows a bad request (``ValueError``) as its
        one-line message instead of raising in viser's thread pool."""

        def run(_event=None):
            try:
                fn()
            except ValueError as err:
                self._say(f"⚠ {err}")
            except Exception as err:  # noqa: BLE001 - shown, not swallowed
                traceback.print_exc()
                self._say(f"⚠ internal error: {type(err).__name__}: {err}")

        return run

    def _run_javascript(self, source: str) -> None:
        # viser 1.1 has no public key-binding API; its RunJavascriptMessage (which it
        # uses itself to load plotly) is replayed to every client that connects.
        from viser import _messages

        self.server._websock_server.queue_message(_messages.RunJavascriptMessage(source=source))
