"""scripts/reproduce_table1.py without training: the tables it writes and its resume
(the commands it runs are the package's own, tested in their layers)."""

import csv
import json

import pytest


@pytest.fixture()
def table1(script):
    return script("reproduce_table1")


def test_tables_and_resume(table1, tmp_path, monkeypatch, capsys):
    calls = []

    def fake(task, method, args):
        calls.append((task, method))
        sr = 50.0 if method == "aea" else 0.0
        return {"method": method, "task": task, "sr": sr, "sr_std": 1.5,
                "na": 100.0 if sr else None, "tl": 1.0 if sr else None, "f_max": 20.5,
                "f_avg": 9.25, "wall_s": 120.0, "trials": args.trials, "seeds": args.seeds}

    monkeypatch.setattr(table1, "run_pair", fake)
    argv = ["--quick", "--tasks", "UL5", "LL5", "--methods", "aea", "bronchocopilot",
            "--root", str(tmp_path / "runs")]
    table1.main(argv)
    assert calls == [("UL5", "aea"), ("UL5", "bronchocopilot"), ("LL5", "aea"),
                     ("LL5", "bronchocopilot")]
    rows = list(csv.DictReader((tmp_path / "runs" / "table1.csv").open()))
    assert list(rows[0]) == ["method", "task", "sr", "sr_std", "na", "tl", "f_max", "f_avg"]
    assert [(r["method"], r["task"], r["sr"], r["na"]) for r in rows] == [
        ("aea", "UL5", "50.0", "100.0"), ("bronchocopilot", "UL5", "0.0", ""),
        ("aea", "LL5", "50.0", "100.0"), ("bronchocopilot", "LL5", "0.0", "")]
    md = (tmp_path / "runs" / "table1.md").read_text()
    assert "| AEA | UL5 | 50.0 +- 1.5 (54.3) |" in md  # the paper's SR beside ours
    assert "| BronchoCopilot | LL5 | 0.0 +- 1.5 (91.3) | - (270) | - (1.01) |" in md
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["rows"] == 4
    # Finished pairs are kept: a second run trains nothing, --redo runs them again.
    calls.clear()
    table1.main(argv)
    assert calls == []
    table1.main(argv[:3] + ["--methods", "aea", "--root", str(tmp_path / "runs"), "--redo"])
    assert calls == [("UL5", "aea")]


def test_bad_counts_are_refused(table1):
    with pytest.raises(SystemExit):
        table1.parse(["--trials", "0"])


def test_tables_only_writes_the_finished_pairs_and_runs_nothing(table1, tmp_path, monkeypatch,
                                                              capsys):
    def fake(task, method, args):
        raise AssertionError(f"--tables-only ran {task} {method}")

    monkeypatch.setattr(table1, "run_pair", fake)
    root = tmp_path / "runs"
    argv = ["--tables-only", "--root", str(root), "--out", str(tmp_path / "out")]
    with pytest.raises(SystemExit, match="no finished pair"):
        table1.main(argv)
    (root / "UR5").mkdir(parents=True)
    (root / "UR5" / "aea.json").write_text(json.dumps(
        {"method": "aea", "task": "UR5", "sr": 25.0, "sr_std": 2.0, "na": 150.0, "tl": 1.1,
         "f_max": 12.0, "f_avg": 6.0, "wall_s": 480.0, "trials": 80, "seeds": 3}))
    table1.main(argv)
    rows = list(csv.DictReader((tmp_path / "out" / "table1.csv").open()))
    assert [(r["method"], r["task"], r["sr"]) for r in rows] == [("aea", "UR5", "25.0")]
    md = (tmp_path / "out" / "table1.md").read_text()
    assert "| AEA | UR5 | 25.0 +- 2.0 (76.2) |" in md
    assert "Not run yet (20): UL5 AEA, UL5 DQNN," in md and "LL5 BronchoCopilot." in md
    assert "UR5 AEA," not in md
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["rows"] == 1
    with pytest.raises(SystemExit, match="--redo"):
        table1.parse(["--tables-only", "--redo"])


def test_a_pair_keeps_how_its_trials_ended(table1, tmp_path, monkeypatch):
    seen = []

    def fake_module(name, argv, log):
        seen.append((name, argv))
        return {"sr": 12.5, "sr_std": 0.0, "na": 200.0, "tl": 1.0, "f_max_01n": 15.0,
                "f_avg_01n": 8.0, "exits": {"success": 1, "time": 7},
                "generation_reached": 2.5, "sr_per_seed": [12.5]}

    monkeypatch.setattr(table1, "_module", fake_module)
    args = table1.parse(["--quick", "--root", str(tmp_path / "runs")])
    row = table1.run_pair("UL5", "aea", args)
    assert seen[0][0] == "jaxbroncho.evaluate" and "--method" in seen[0][1]
    assert row["sr"] == 12.5 and row["f_max"] == 15.0 and row["trials"] == 8
    assert row["exits"] == {"success": 1, "time": 7} and row["generation_reached"] == 2.5


def test_the_record_keeps_rows_from_another_machine(table1, tmp_path, monkeypatch):
    """A pair kept in OUT/table1-rows.json (committed) is not run again on a machine
    without its run folder; a new pair joins the record with its provenance."""
    calls = []

    def fake(task, method, args):
        calls.append((task, method))
        return {"method": method, "task": task, "sr": 80.0, "sr_std": 0.0, "na": 90.0,
                "tl": 1.0, "f_max": 15.0, "f_avg": 5.0, "wall_s": 60.0, "trials": 80,
                "seeds": 3}

    monkeypatch.setattr(table1, "run_pair", fake)
    out = tmp_path / "out"
    out.mkdir()
    earlier = {"method": "bronchocopilot", "task": "LL5", "sr": 100.0, "sr_std": 0.0,
               "na": 78.0, "tl": 0.91, "f_max": 18.6, "f_avg": 3.4, "wall_s": 1260.0}
    (out / "table1-rows.json").write_text(json.dumps({"LL5 bronchocopilot": earlier}))
    argv = ["--tasks", "LL5", "--methods", "sum", "bronchocopilot",
            "--root", str(tmp_path / "fresh-runs"), "--out", str(out)]
    table1.main(argv)
    assert calls == [("LL5", "sum")]
    record = json.loads((out / "table1-rows.json").read_text())
    assert record["LL5 bronchocopilot"] == earlier
    assert {"commit", "date", "machine"} <= set(record["LL5 sum"])
    rows = list(csv.DictReader((out / "table1.csv").open()))
    # the canonical order (task, then method), whatever the call named
    assert [(r["method"], r["sr"]) for r in rows] == [("sum", "80.0"), ("bronchocopilot", "100.0")]
    md = (out / "table1.md").read_text()
    assert "| BronchoCopilot | LL5 | 100.0 +- 0.0 (91.3) | 78 (270) |" in md
    assert "Not run yet (19):" in md
    # --redo runs a recorded pair again and replaces its row
    table1.main(argv[:3] + ["bronchocopilot"] + argv[5:] + ["--redo"])
    assert calls[-1] == ("LL5", "bronchocopilot")
    assert json.loads((out / "table1-rows.json").read_text())["LL5 bronchocopilot"]["sr"] == 80.0
