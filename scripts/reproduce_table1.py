"""Table I of the paper on this simulator: 7 methods x 3 tasks, trained and evaluated.

    python scripts/reproduce_table1.py                 # the full run (resumable)
    python scripts/reproduce_table1.py --quick         # a reduced run (small budgets)
    python scripts/reproduce_table1.py --tasks UL5 --methods aea bronchocopilot
    python scripts/reproduce_table1.py --tables-only  # the tables of the pairs finished so far

Each (task, method) is a subprocess of the package's own commands. Its run
folder (checkpoints, the command's log) is ``ROOT/TASK/METHOD`` (ROOT:
``runs/table1``, or ``runs/table1-quick``), and its result row, with the
commit, date and machine that made it, is kept in ``OUT/table1-rows.json``
(committed with the tables, so the table grows across sittings and machines;
``ROOT/TASK/METHOD.json`` holds a copy). A finished pair is not run again, so a
killed run continues where it stopped (``--redo`` runs the named pairs again),
and the tables always hold every finished pair, whichever pairs a call names.
The methods:

- ``aea``: ``evaluate --method aea`` (the image-based centreline follower);
- ``dqnn``: ``agents.dqn`` (a DQN on the images), then ``evaluate --method dqnn``;
- ``wo_p``, ``wo_v``, ``concat``, ``sum``, ``bronchocopilot``: ``train`` with
  ``--modality vision``, ``--modality proprio``, ``--fusion concat``,
  ``--fusion sum`` or nothing (the small preset with its settings per task,
  ``agents.config.SMALL_TASK_SETTINGS``; all stages), then
  ``evaluate`` over the seeds. The variants of one task share the stage I
  dataset and the explorer demonstrations (copied from the first finished
  variant of the task: the same env config and seed make them the same).

SR is the mean and standard deviation over ``--seeds`` reset seeds of
``--trials`` trials each; NA and TL over the successful trials; F max and F avg
in the paper's 0.1 N. Writes ``OUT/table1.csv`` (one row per method and task:
method, task, sr, sr_std, na, tl, f_max, f_avg) and ``OUT/table1.md`` (the
table with the paper's numbers beside ours, and each pair's wall time),
``OUT`` = docs/results (``--quick``: ``ROOT``), after every finished pair.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import platform
import shutil
import subprocess
import sys
import time
from pathlib import Path

TASKS = ("UL5", "UR5", "LL5")
METHODS = ("aea", "dqnn", "wo_p", "wo_v", "concat", "sum", "bronchocopilot")
VARIANTS = {"wo_p": ["--modality", "vision"], "wo_v": ["--modality", "proprio"],
            "concat": ["--fusion", "concat"], "sum": ["--fusion", "sum"], "bronchocopilot": []}
LABELS = {"aea": "AEA", "dqnn": "DQNN", "wo_p": "w/o P", "wo_v": "w/o V", "concat": "concat",
          "sum": "sum", "bronchocopilot": "BronchoCopilot"}
# The paper's Table I, SR % (upper-left, upper-right, lower-left); its other
# columns are given for BronchoCopilot only (NA, TL).
PAPER_SR = {"aea": (54.3, 76.2, 89.8), "dqnn": (0.0, 0.0, 23.8), "wo_p": (43.6, 57.7, 92.6),
            "wo_v": (91.2, 73.3, 86.7), "concat": (91.5, 82.7, 63.3),
            "sum": (83.4, 85.6, 28.6), "bronchocopilot": (97.1, 95.5, 91.3)}
PAPER_NA_TL = {"UL5": (223, 0.96), "UR5": (289, 0.95), "LL5": (270, 1.01)}
COLUMNS = ("method", "task", "sr", "sr_std", "na", "tl", "f_max", "f_avg")
# Shared by the variants of a task (the stage I dataset, the demonstrations).
SHARED = ("dataset.npz", "dataset.json", "demos.npz", "demos.json")
# --quick's train arguments, both tables: the bc preset's imitation warm start
# (the reward alone does not reach a target in 20,000 steps) on 32 envs with 8
# demonstrations.
QUICK_TRAIN = ("--config", "bc", "--envs", "32", "--bc-warm-start", "8")


def run_arguments(ap: argparse.ArgumentParser, table: str, seeds: int) -> None:
    """The arguments both tables' scripts take: trials and seeds, folders, --redo."""
    ap.add_argument("--trials", type=int, default=None, help="per seed (80; --quick 8)")
    ap.add_argument("--seeds", type=int, default=None, help=f"reset seeds ({seeds}; --quick 1)")
    ap.add_argument("--root", default=None, help=f"run folders (runs/{table}[-quick])")
    ap.add_argument("--out", default=None, help="tables (docs/results; --quick: ROOT)")
    ap.add_argument("--redo", action="store_true", help="run the named pairs again")
    ap.add_argument("--tables-only", action="store_true",
                    help="run nothing: write the tables from the named pairs that have "
                         "finished (a partial run's tables) and list the others")


def run_defaults(args, table: str, seeds: int) -> None:
    """Fill in ``run_arguments``' defaults (``--quick``'s where it is given)."""
    q = args.quick
    if args.trials is None:
        args.trials = 8 if q else 80
    if args.seeds is None:
        args.seeds = 1 if q else seeds
    args.root = Path(args.root or (f"runs/{table}-quick" if q else f"runs/{table}"))
    args.out = Path(args.out or (args.root if q else "docs/results"))
    if args.tables_only and args.redo:
        raise SystemExit("--tables-only runs nothing, so --redo does not apply")


def not_run_line(missing: list[str]) -> list[str]:
    """The tables' line naming the pairs that have not finished (none: no line)."""
    return ["", f"Not run yet ({len(missing)}): {', '.join(missing)}."] if missing else []


def parse(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tasks", nargs="+", default=list(TASKS), choices=TASKS)
    ap.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    ap.add_argument("--dqnn-steps", type=int, default=None,
                    help="DQNN env steps (100,000; --quick 5,000)")
    ap.add_argument("--quick", action="store_true",
                    help="a reduced run: 20,000 PPO steps on 32 envs, 8 demonstrations, "
                         "fewer trials and seeds; checks the pipeline, not the paper's claim")
    run_arguments(ap, "table1", seeds=3)
    args = ap.parse_args(argv)
    run_defaults(args, "table1", seeds=3)
    if args.dqnn_steps is None:
        args.dqnn_steps = 5_000 if args.quick else 100_000
    if args.trials < 1 or args.seeds < 1 or args.dqnn_steps < 1:
        ap.error("--trials, --seeds and --dqnn-steps must be at least 1")
    return args


def load_record(path: Path) -> dict[str, dict]:
    """The finished pairs' rows kept in ``path`` (``OUT/TABLE-rows.json``), by key
    ("TASK METHOD", "CASE gG"); none: empty. Committed with the tables, so a table
    grows across sittings and machines: the run folders under ROOT (checkpoints,
    logs) stay on the machine that ran them."""
    if not path.exists():
        return {}
    rows = json.loads(path.read_text())
    if not isinstance(rows, dict):
        raise SystemExit(f"{path}: expected an object of rows by pair, got {type(rows).__name__}")
    return rows


def save_record(path: Path, record: dict[str, dict]) -> None:
    """Write ``record`` to ``path`` (through a temporary file, so a killed run leaves
    the old record whole)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(record, indent=1) + "\n")
    tmp.replace(path)


def provenance() -> dict:
    """Where a row was made: the commit (``-dirty`` with uncommitted changes), the
    date, the machine's cores and processor."""
    here = Path(__file__).resolve().parent

    def git(*a):
        done = subprocess.run(["git", *a], cwd=here, capture_output=True, text=True)
        return done.stdout.strip() if done.returncode == 0 else None

    sha = git("rev-parse", "--short", "HEAD")
    # The tables and the record this script writes itself do not make a row dirty.
    if sha and git("status", "--porcelain", "--untracked-files=no", "--", ":/",
                   ":(top,exclude)docs/results"):
        sha += "-dirty"
    cpu = platform.processor() or platform.machine()
    try:
        cpu = next(line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo")
                   if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return {"commit": sha, "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
            "machine": f"{os.cpu_count()} cores, {cpu}"}


def resume(pairs, record: dict[str, dict], path: Path, args, run, tables, summary,
           failed: dict[str, dict]) -> None:
    """Run the named pairs not finished yet; keep the finished ones.

    ``pairs``: ``(key, label, done)`` triples, ``done`` the pair's ``.json`` in its
    run folder (written only once it has finished). A pair in ``record`` (the
    committed rows, ``path``) or with a ``done`` file is kept unless ``args.redo``;
    with ``args.tables_only`` nothing runs. ``run(key)`` trains and evaluates one
    pair and returns its row; a row with ``"failed"`` goes into ``failed`` (shown
    in the tables, not kept, so a next call runs it again) and the others still
    run. After each pair the record is saved and ``tables()`` rewrites the tables;
    ``summary(row)`` is the progress line's tail."""
    for key, label, done in pairs:
        if key in record and not args.redo:
            print(f"{label}: kept ({path})", flush=True)
            continue
        if done.exists() and not args.redo:
            record[key] = json.loads(done.read_text())
            print(f"{label}: kept ({done})", flush=True)
        elif args.tables_only:
            print(f"{label}: not run yet", flush=True)
            continue
        else:
            done.parent.mkdir(parents=True, exist_ok=True)
            print(f"{label}: running (log {done.with_suffix('.log')})", flush=True)
            row = run(key)
            if row.get("failed"):
                failed[key] = row
                print(f"{label}: FAILED: {row['failed']}", flush=True)
                tables()
                continue
            row.update(provenance())
            done.write_text(json.dumps(row, indent=1))  # only once it has finished
            record[key] = row
            print(f"{label}: {summary(row)}", flush=True)
        save_record(path, record)
        tables()


def _module(name: str, argv: list[str], log: Path) -> dict:
    """Run ``python -m name argv --json``; its last stdout line as a dict.
    Its stderr goes to ``log``; a failure raises ``SystemExit`` naming the log."""
    cmd = [sys.executable, "-m", name, *argv, "--json", "--no-progress"]
    with log.open("a") as err:
        err.write(f"$ {' '.join(cmd)}\n")
        err.flush()
        done = subprocess.run(cmd, stdout=subprocess.PIPE, stderr=err, text=True)
    lines = done.stdout.strip().splitlines()
    if done.returncode or not lines:
        raise SystemExit(f"reproduce_table1: `{' '.join(cmd)}` failed (rc {done.returncode}); "
                         f"see {log}")
    return json.loads(lines[-1])


def _evaluate(run: Path | None, method: str, task: str, args, log: Path) -> dict:
    argv = [str(run)] if run is not None else ["--task", task]
    if method in ("aea", "dqnn"):
        argv += ["--method", method]
    return _module("jaxbroncho.evaluate", argv + ["--trials", str(args.trials),
                                                  "--seeds", str(args.seeds),
                                                  "--greedy-only"], log)


def _share_inputs(task_dir: Path, run: Path) -> None:
    """Copy a finished variant's dataset and demonstrations into ``run`` (new)."""
    run.mkdir(parents=True, exist_ok=True)
    for sibling in sorted(task_dir.iterdir()):
        if sibling.is_dir() and sibling != run and (sibling / "dataset.npz").exists():
            for name in SHARED:
                if (sibling / name).exists() and not (run / name).exists():
                    shutil.copy2(sibling / name, run / name)
            return


def run_pair(task: str, method: str, args) -> dict:
    """Train (where the method trains) and evaluate one pair; its result row."""
    task_dir = args.root / task
    task_dir.mkdir(parents=True, exist_ok=True)
    log = task_dir / f"{method}.log"
    t0 = time.perf_counter()
    if method == "aea":
        ev = _evaluate(None, method, task, args, log)
        trained = {}
    elif method == "dqnn":
        run = task_dir / "dqnn"
        trained = _module("jaxbroncho.agents.dqn", ["--task", task, "--steps",
                                                    str(args.dqnn_steps), "--logdir", str(run)],
                          log)
        ev = _evaluate(run, method, task, args, log)
    else:
        run = task_dir / method
        _share_inputs(task_dir, run)
        # --quick logs every update (20 points a curve for fig4_curves.py, not 4).
        quick = ([*QUICK_TRAIN, "--steps", "20000", "--log-every", "1"] if args.quick else [])
        # One trial in train's own evaluation: the table's is the seeds' below.
        trained = _module("jaxbroncho.train", ["--task", task, "--logdir", str(run), "--trials",
                                               "1", *quick, *VARIANTS[method]], log)
        ev = _evaluate(run, method, task, args, log)
    row = {"method": method, "task": task, "sr": ev["sr"], "sr_std": ev["sr_std"],
           "na": ev["na"], "tl": ev["tl"], "f_max": ev["f_max_01n"], "f_avg": ev["f_avg_01n"],
           "wall_s": round(time.perf_counter() - t0, 1), "trials": args.trials,
           "seeds": args.seeds, "train": {k: trained[k] for k in ("env_steps", "wall_s")
                                          if k in trained}}
    # Kept for the reader, not the tables: how the trials ended and how deep they went.
    row.update({k: ev[k] for k in ("exits", "generation_reached", "sr_per_seed") if k in ev})
    return row


def _fmt(x, digits=1):
    return "-" if x is None else f"{x:.{digits}f}"


def write_csv(path: Path, rows: list[dict], columns) -> None:
    """``rows`` as CSV with ``columns`` (floats to 3 decimals, None empty)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=columns, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if r[k] is None else round(r[k], 3) if isinstance(r[k], float)
                            else r[k]) for k in columns})


def write_tables(rows: list[dict], out: Path, args, missing: list[str] = ()) -> None:
    """``table1.csv`` and ``table1.md`` from the finished rows; ``missing``: the
    named pairs not run yet ("TASK METHOD")."""
    write_csv(out / "table1.csv", rows, COLUMNS)
    lines = ["# Table I on this simulator", "",
             f"{args.trials} trials x {args.seeds} reset seeds per pair"
             f"{' (--quick: reduced budgets, not the paper claim)' if args.quick else ''}; "
             "SR in %, mean +- std over the seeds; NA and TL over the successful trials; "
             "F in 0.1 N. The paper's SR (another simulator and anatomy) in brackets.", "",
             "| method | task | SR (paper) | NA (paper) | TL (paper) | F max | F avg | wall |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        i = TASKS.index(r["task"])
        na_p, tl_p = PAPER_NA_TL[r["task"]] if r["method"] == "bronchocopilot" else ("", "")
        lines.append(
            f"| {LABELS[r['method']]} | {r['task']} | {_fmt(r['sr'])} +- {_fmt(r['sr_std'])} "
            f"({PAPER_SR[r['method']][i]}) | {_fmt(r['na'], 0)} ({na_p}) | "
            f"{_fmt(r['tl'], 2)} ({tl_p}) | {_fmt(r['f_max'])} | {_fmt(r['f_avg'])} | "
            f"{r['wall_s'] / 60:.0f} min |".replace(" ()", ""))
    lines += not_run_line(list(missing))
    lines += ["", "Made by `python scripts/reproduce_table1.py"
              f"{' --quick' if args.quick else ''}`; the rows, with the commit and machine "
              f"of each, in `{args.out}/table1-rows.json`; each pair's command and log in "
              f"`{args.root}/TASK/METHOD.log` (not committed)."]
    (out / "table1.md").write_text("\n".join(lines) + "\n")


def main(argv=None) -> None:
    args = parse(argv)
    path = args.out / "table1-rows.json"
    record = load_record(path)

    def tables():
        keys = [(t, m) for t in TASKS for m in METHODS]
        write_tables([record[f"{t} {m}"] for t, m in keys if f"{t} {m}" in record], args.out,
                     args, [f"{t} {LABELS[m]}" for t, m in keys if f"{t} {m}" not in record])

    resume([(f"{t} {m}", f"{t} {m}", args.root / t / f"{m}.json")
            for t in args.tasks for m in args.methods],
           record, path, args, lambda key: run_pair(*key.split(), args), tables,
           lambda row: f"SR {_fmt(row['sr'])}% in {row['wall_s'] / 60:.0f} min",
           failed={})  # run_pair raises on a failed command: none are collected
    if not record:
        raise SystemExit(f"reproduce_table1: no finished pair in {path} or under {args.root} "
                         "among the named tasks and methods")
    tables()
    print(json.dumps({"rows": len(record), "csv": str(args.out / "table1.csv"),
                      "md": str(args.out / "table1.md")}))


if __name__ == "__main__":
    main()
