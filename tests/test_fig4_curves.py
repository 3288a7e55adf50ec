"""scripts/fig4_curves.py on hand-made training logs: the smoothing against values
worked by hand, the runs it finds, and the figure it writes."""

import csv

import numpy as np
import pytest


@pytest.fixture()
def fig4(script):
    return script("fig4_curves")


def test_smoothing_by_hand(fig4):
    # r = 0.5: s = 4, 0.5*4 + 0.5*2 = 3, (nan keeps 3), 0.5*3 + 0.5*7 = 5.
    s = fig4.smooth(np.array([np.nan, 4.0, 2.0, np.nan, 7.0]), 0.5)
    np.testing.assert_allclose(s, [np.nan, 4.0, 3.0, 3.0, 5.0])
    # The paper's r = 0.95 on a step from 0 to 1: 1 - 0.95^i after i steps.
    s = fig4.smooth(np.r_[0.0, np.ones(20)])
    np.testing.assert_allclose(s, 1.0 - 0.95 ** np.arange(21))
    with pytest.raises(ValueError, match="smoothing factor"):
        fig4.smooth(np.ones(3), 1.0)


def _log(path, steps, returns, success):
    path.parent.mkdir(parents=True)
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["update", "env_steps", "train/return", "train/success_rate", "loss"])
        for i, (n, r, s) in enumerate(zip(steps, returns, success, strict=True)):
            w.writerow([i, n, r, "" if s is None else s, 0.1])


def test_figure_from_the_runs_found(fig4, tmp_path, capsys):
    root = tmp_path / "runs"
    _log(root / "UL5" / "bronchocopilot" / "metrics.csv", [100, 200, 300], [-5, 0, 4],
         [0.0, None, 0.5])
    _log(root / "UL5" / "sum" / "metrics.csv", [100, 200], [-6, -3], [0.0, 0.1])
    _log(root / "LL5" / "wo_v" / "metrics.csv", [100, 200], [-2, 1], [0.2, 0.3])
    runs = fig4.find_runs(root, fig4.TASKS, fig4.VARIANTS)
    assert set(runs["UL5"]) == {"bronchocopilot", "sum"} and not runs["UR5"]
    out = tmp_path / "fig4.png"
    fig4.main(["--root", str(root), "--out", str(out)])
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    err = capsys.readouterr().err
    assert "UL5: 2 variants (no run: wo_v, wo_p, concat)" in err
    assert "UR5: 0 variants" in err


def test_clear_errors(fig4, tmp_path):
    with pytest.raises(SystemExit, match="no metrics.csv under"):
        fig4.main(["--root", str(tmp_path)])
    bad = tmp_path / "UL5" / "sum" / "metrics.csv"
    bad.parent.mkdir(parents=True)
    bad.write_text("update,env_steps\n0,100\n")
    with pytest.raises(SystemExit, match="no column train/return"):
        fig4.main(["--root", str(tmp_path)])
