"""The viewer's server and GUI without a browser: the page is served, each control is
wired to the session, and bad input stops the command with one line."""

import socket
import subprocess
import sys
import time
import urllib.request

import numpy as np
import pytest

from jaxbroncho.viewer import server as cli
from jaxbroncho.viewer.app import ACTION_KEYS, UNDO_LABEL, action_label, key_bindings, key_script


def test_the_page_is_served(server, shared_app):
    with urllib.request.urlopen(f"http://127.0.0.1:{server.get_port()}/", timeout=10) as r:
        assert r.status == 200 and b"<html" in r.read().lower()


def test_each_action_button_takes_its_action(app):
    s = app.session
    for a in (0, 0, 6, 8):
        before = np.asarray(s.state.pipeline_state.robot.actuation.vector)
        app.action_buttons[a].value = True  # what a click does on the server
        after = np.asarray(s.state.pipeline_state.robot.actuation.vector)
        assert s.actions[-1] == a and not np.array_equal(before, after)
        name = action_label(a).rpartition(" [")[0]
        assert app.status.startswith(f"{name}: step {len(s.actions)} in ")
    assert "| steps | 4 (showing 4 of 4) |" in app.metrics_md.content
    app.undo_button.value = True
    assert s.actions == [0, 0, 6] and app.step_slider.value == 3


def test_the_keys_are_distinct_and_leave_the_camera_keys_alone():
    keys = key_bindings()
    assert len(set(ACTION_KEYS)) == 12 and len(keys) == 13
    assert not set(keys) & set("wasdqeWASDQE")
    assert sorted(keys.values()) == sorted([action_label(a) for a in range(12)] + [UNDO_LABEL])
    js = key_script()
    for label in keys.values():
        assert label in js


def test_the_scene_follows_the_robot(app):
    view0 = app.refresh()
    app.press(0)
    view1 = app.session.view()
    assert view1.metrics["steps"] == 1
    assert not np.allclose(view0.sheath, view1.sheath)
    assert app.latency_ms is not None and app.latency_ms < 1000
    assert app.camera_image.image.shape == (64, 64, 3)  # 16 px frame shown at 4x


def test_an_action_answers_within_100_ms(app):
    app.press(0)  # the first copy back from a new state shape, if any
    ms = []
    for a in (0, 2, 3, 6, 7, 1, 4, 5):
        app.press(a)
        ms.append(app.latency_ms)
    assert np.median(ms) < 100, ms


def test_task_reset_and_bad_task_through_the_gui(app):
    s = app.session
    app.press(0)
    app.task_input.value = "LL5"  # generation 5 does not exist in the small test tree
    assert app.status.startswith("⚠") and "\n" not in app.status
    assert s.task == "LUL:4" and s.actions == [0]
    app.other_task.value = "LLL:3"
    app.other_task_button.value = True
    assert s.task == "LLL:3" and s.actions == [] and app.task_input.value == "LLL:3"
    app.next_button.value = True
    assert s.seed == 1 and app.seed_input.value == 1


def test_save_load_and_play_through_the_gui(app, tmp_path):
    for a in (0, 0, 6):
        app.press(a)
    app.file_input.value = str(tmp_path / "hand.npz")
    app.save_button.value = True
    assert app.status.startswith("saved 3 steps")
    app.reset(4)
    app.load_button.value = True
    assert app.status.startswith("loaded 3 steps") and app.session.cursor == 0
    app.play_button.value = True
    # The playback thread moves the cursor, then redraws (the slider follows):
    # wait for both, or a check between the two races it.
    deadline = time.time() + 10
    while (app.session.cursor < 3 or app.step_slider.value < 3) and time.time() < deadline:
        time.sleep(0.05)
    assert app.session.cursor == 3 and app.step_slider.value == 3
    app.step_slider.value = 1
    assert app.session.cursor == 1
    (tmp_path / "junk.npz").write_text("junk")
    app.file_input.value = str(tmp_path / "junk.npz")
    app.load_button.value = True
    assert app.status.startswith("⚠") and "is not a jaxbroncho recording" in app.status
    assert len(app.session.states) == 4  # the playback is still there


def _cli_error(capsys, argv):
    with pytest.raises(SystemExit) as stop:
        cli.main(argv)
    err = capsys.readouterr().err.strip()
    assert stop.value.code == 2 and err.startswith("viewer: ") and "\n" not in err
    return err


def test_an_imported_case_file_is_accepted(small_airway, tmp_path):
    """``--case case.npz`` (``airways.load``'s output) passes the checks; a case
    file that is not one is refused in one line."""
    from jaxbroncho.airways.airway import save_case
    from jaxbroncho.viewer.server import parse, validate

    path = tmp_path / "mine.npz"
    save_case(small_airway, str(path))
    cfg, rec = validate(parse(["--case", str(path), "--task", "LUL:2", "--port", "0"]))
    assert cfg.case == str(path) and rec is None
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"\x00" * 64)
    with pytest.raises(ValueError, match="case file"):
        validate(parse(["--case", str(junk), "--port", "0"]))


def test_bad_command_lines_stop_with_one_line(capsys, tmp_path):
    assert "unknown case 'nope'; known cases: default" in _cli_error(capsys, ["--case", "nope"])
    assert "lobe 'XYZ' unknown" in _cli_error(capsys, ["--task", "XYZ:3"])
    assert "random draws a target" in _cli_error(capsys, ["--task", "random"])
    assert "use a port number" in _cli_error(capsys, ["--port", "70000"])
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"\x00" * 64)
    assert "is not a jaxbroncho recording" in _cli_error(capsys, ["--play", str(junk)])
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        err = _cli_error(capsys, ["--port", str(port)])
    assert err == f"viewer: port {port} on 127.0.0.1 is in use; choose another with --port"


def test_the_module_runs_from_the_command_line():
    out = subprocess.run([sys.executable, "-m", "jaxbroncho.viewer", "--case", "nope"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 2
    assert out.stderr.strip().splitlines()[-1].startswith("viewer: unknown case 'nope'")


def test_the_command_serves_until_interrupted(monkeypatch, capsys, viewer_env, small_airway,
                                              session, tmp_path):
    """``main`` end to end on the small env (its airway, env and compiled session stand in
    for the case's): it serves on the port it prints, and stops on Ctrl-C."""
    import jaxbroncho.airways
    import jaxbroncho.env
    import jaxbroncho.viewer.session

    rec_path = tmp_path / "one.npz"
    served = {}

    def interrupt(_seconds):
        port = int(capsys.readouterr().out.strip().rpartition(":")[2].split()[0])
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=10) as r:
            served["status"] = r.status
        raise KeyboardInterrupt

    monkeypatch.setattr(jaxbroncho.airways, "build_airway", lambda case: small_airway)
    monkeypatch.setattr(jaxbroncho.env, "BronchoEnv", lambda cfg, airway: viewer_env)
    monkeypatch.setattr(jaxbroncho.viewer.session, "Session", lambda env, seed: session)
    monkeypatch.setattr(cli.time, "sleep", interrupt)
    cli.main(["--task", "LUL:4", "--port", "0", "--recording", str(rec_path)])
    assert served == {"status": 200}


def test_the_viewer_bench_reports_in_the_bench_contract(viewer_env, small_airway):
    """A real (3-action) run of the viewer bench: its report keeps the contract every
    bench keeps (``jaxbroncho.bench.check_report``), with rates that agree with its own
    latencies. The session's programs are the shared session's (the persistent cache)."""
    from jaxbroncho.bench import check_report
    from jaxbroncho.viewer.app import surface_mesh
    from jaxbroncho.viewer.bench import bench_viewer

    out = check_report("viewer", bench_viewer(viewer_env, actions=3, progress=False,
                                              wall=surface_mesh(small_airway, 4, progress=False)))
    assert out["actions"] == 3 and out["batch"] == 1
    assert out["seconds"] == pytest.approx(out["p50_ms"] / 1e3, rel=1e-2)
    assert out["per_s"] == pytest.approx(1 / out["seconds"], rel=1e-6)
    assert 0 < out["step_ms"] and out["p50_ms"] <= out["max_ms"]
