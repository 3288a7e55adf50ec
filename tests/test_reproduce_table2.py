"""scripts/reproduce_table2.py without training: its tables, its resume, and that the
encoder is trained once, only when a pair has to run (the commands it runs are the
package's own, tested in their layers)."""

import csv
import json

import pytest


@pytest.fixture()
def table2(script):
    return script("reproduce_table2")


def test_tables_and_resume(table2, tmp_path, monkeypatch, capsys):
    calls, sources = [], []

    def fake_source(args):
        sources.append(args.root)
        return tmp_path / "enc"

    def fake(case, generation, source, args):
        calls.append((case, generation))
        assert source == tmp_path / "enc"
        if generation == 6:  # no such branch in the case: an empty cell
            return {"case": case, "generation": 6, "task": None, "sr": None, "sr_std": None,
                    "na": None, "tl": None, "f_max": None, "f_avg": None, "train_s": None,
                    "note": "the tree has no generation-6 branch"}
        return {"case": case, "generation": generation, "task": f"LUL:{generation}",
                "sr": 100.0 / generation, "sr_std": 0.0, "na": 50.0, "tl": 1.0, "f_max": 20.5,
                "f_avg": 9.25, "train_s": 600.0}

    monkeypatch.setattr(table2, "source_encoder", fake_source)
    monkeypatch.setattr(table2, "run_pair", fake)
    argv = ["--quick", "--cases", "case1", "case3", "--generations", "2", "6",
            "--root", str(tmp_path / "runs")]
    table2.main(argv)
    assert calls == [("case1", 2), ("case1", 6), ("case3", 2), ("case3", 6)]
    assert len(sources) == 1  # one encoder for every pair
    rows = list(csv.DictReader((tmp_path / "runs" / "table2.csv").open()))
    assert list(rows[0]) == ["case", "generation", "task", "sr", "sr_std", "na", "tl", "f_max",
                             "f_avg", "train_s"]
    assert [(r["case"], r["generation"], r["task"], r["sr"]) for r in rows] == [
        ("case1", "2", "LUL:2", "50.0"), ("case1", "6", "", ""), ("case3", "2", "LUL:2", "50.0"),
        ("case3", "6", "", "")]
    md = (tmp_path / "runs" / "table2.md").read_text()
    # ours beside the paper's (case I gen 2: 100.0, gen 6: 59.8), the time a target
    assert "| case1 | 50.0 LUL (100.0) | - (59.8) | 10 min a target |" in md
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["rows"] == 4
    # Finished pairs are kept: a second run trains nothing (not even the encoder).
    calls.clear()
    sources.clear()
    table2.main(argv)
    assert calls == [] and sources == []
    table2.main(argv[:3] + ["--generations", "2", "--root", str(tmp_path / "runs"), "--redo"])
    assert calls == [("case1", 2)]
    # --tables-only: every finished pair's tables (not only the named ones), nothing
    # run (no encoder either), the unfinished pairs listed.
    calls.clear()
    sources.clear()
    table2.main(["--quick", "--cases", "case1", "case2", "--generations", "2",
                 "--root", str(tmp_path / "runs"), "--tables-only"])
    assert calls == [] and sources == []
    md = (tmp_path / "runs" / "table2.md").read_text()
    assert "| case1 | 50.0 LUL (100.0) | - (59.8) | 10 min a target |" in md
    assert "| case3 | 50.0 LUL (100.0) | - (76.6) | 10 min a target |" in md
    assert "Not run yet (11): case1 gen 3, case1 gen 4, case1 gen 5, case2 gen 2," in md


def test_bad_arguments_are_refused(table2, tmp_path):
    for argv in (["--trials", "0"], ["--lobes", "XYZ"], ["--encoder", str(tmp_path)]):
        with pytest.raises(SystemExit):
            table2.parse(argv)


def test_a_failed_pair_leaves_the_others_and_runs_again(table2, tmp_path, monkeypatch, capsys):
    calls = []

    def fake(case, generation, source, args):
        calls.append(generation)
        row = {**dict.fromkeys(table2.COLUMNS), "case": case, "generation": generation,
               "task": f"LUL:{generation}"}
        if generation == 3:
            return {**row, "failed": "train failed (rc 1); see g3.log"}
        return {**row, "sr": 75.0, "sr_std": 0.0, "train_s": 60.0}

    monkeypatch.setattr(table2, "source_encoder", lambda args: tmp_path / "enc")
    monkeypatch.setattr(table2, "run_pair", fake)
    argv = ["--quick", "--cases", "case2", "--generations", "2", "3", "4",
            "--root", str(tmp_path / "runs")]
    with pytest.raises(SystemExit, match="1 pair\\(s\\) failed: case2 gen 3"):
        table2.main(argv)
    assert calls == [2, 3, 4]  # the pairs after the failed one still ran
    out = capsys.readouterr().out
    assert "case2 gen 3: FAILED: train failed (rc 1); see g3.log" in out
    assert json.loads(out.strip().splitlines()[-1])["failed"] == ["case2 gen 3"]
    md = (tmp_path / "runs" / "table2.md").read_text()
    assert "| case2 | 75.0 LUL (100.0) | failed LUL (92.4) | 75.0 LUL (83.5) |" in md
    calls.clear()  # the failed pair was not kept: a second call runs it alone again
    with pytest.raises(SystemExit):
        table2.main(argv)
    assert calls == [3]
