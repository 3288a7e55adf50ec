"""Table II of the paper on this simulator: transfer to other anatomies.

    python scripts/reproduce_table2.py                  # the full run (resumable)
    python scripts/reproduce_table2.py --quick          # a reduced run (small budgets)
    python scripts/reproduce_table2.py --encoder runs/ul5-small --cases case1

The paper freezes stages I and II (the encoder trained on its first anatomy)
and trains only the RL module (actor and critic) on each new case, for targets
at generations 2 to 6, then counts successes over 80 trials. Here:

1. the encoder: ``--encoder RUN`` (a finished train run folder whose
   ``encoder/`` is copied), or else ``train --stage encoder`` on the default
   case's UL5 (stages I and II of the small preset) into ``ROOT/encoder``;
2. for each case (``case1``-``case3``: generated anatomies that stand in for
   the paper's EXACT'09 scans, docs/airways.md) and generation G, the target
   ``LOBE:G`` (apical rule) in the first of ``--lobes`` (default LUL, then
   RLL) whose tree has a generation-G branch there wide enough for the
   endoscope along its whole path (in case1 and case3 no generation-6 LUL
   branch is; none at all gives an empty cell): ``train --stage 3
   --freeze-encoder --case CASE --task LOBE:G`` with the copied encoder, then
   ``evaluate`` over ``--seeds`` reset seeds of ``--trials`` trials.

Each pair's result row is kept in ``OUT/table2-rows.json`` (committed with the
tables, with the commit, date and machine that made it; a copy in
``ROOT/CASE/gG.json``, the command log beside it); a finished pair is not run
again (``--redo`` runs the named pairs again), and the tables hold every
finished pair, whichever a call names. A pair
whose command fails is a 'failed' cell; the other pairs still run, the
script exits non-zero at the end, and a second call runs the failed ones
again. ROOT is
``runs/table2`` (``--quick``: ``runs/table2-quick``). Writes ``OUT/table2.csv``
(one row per case and generation: case, generation, task, sr, sr_std, na, tl,
f_max, f_avg, train_s) and ``OUT/table2.md`` (SR by generation, the paper's
beside, and the transfer training time), OUT = docs/results (``--quick``: ROOT),
after every finished pair. The training time is the stage III command's wall
time (PPO, with the explorer episodes its start states are drawn from, or
``--quick``'s imitation warm start; compilation included), without the
evaluation.
"""

from __future__ import annotations

import argparse
import functools
import json
import shutil
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from reproduce_table1 import (  # noqa: E402  (the same subprocess contract and arguments)
    QUICK_TRAIN,
    _fmt,
    _module,
    load_record,
    not_run_line,
    resume,
    run_arguments,
    run_defaults,
    write_csv,
)

CASES = ("case1", "case2", "case3")
GENERATIONS = (2, 3, 4, 5, 6)
# The paper's Table II, SR % by generation 2-6 (its cases are EXACT'09 scans).
PAPER_SR = {"case1": (100.0, 96.6, 91.2, 83.3, 59.8), "case2": (100.0, 92.4, 83.5, 79.3, 43.7),
            "case3": (100.0, 94.2, 88.7, 85.4, 76.6)}
PAPER_TRANSFER_H = 0.68  # the paper's mean transfer training time (5th-generation targets)
COLUMNS = ("case", "generation", "task", "sr", "sr_std", "na", "tl", "f_max", "f_avg", "train_s")


def parse(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", nargs="+", default=list(CASES), choices=CASES)
    ap.add_argument("--generations", nargs="+", type=int, default=list(GENERATIONS),
                    choices=GENERATIONS)
    ap.add_argument("--lobes", nargs="+", default=["LUL", "RLL"],
                    help="the targets' lobe, in order of preference (default LUL RLL)")
    ap.add_argument("--encoder", default=None,
                    help="a train run folder whose encoder/ is transferred (default: "
                         "train --stage encoder on the default case's UL5 into ROOT/encoder)")
    ap.add_argument("--steps", type=int, default=None,
                    help="PPO env steps per pair (the small preset's 600,000; --quick 20,000)")
    ap.add_argument("--quick", action="store_true",
                    help="a reduced run: 20,000 PPO steps on 32 envs, the bc preset with 8 "
                         "demonstrations, 8 trials; checks the pipeline, not the paper's claim")
    run_arguments(ap, "table2", seeds=1)
    args = ap.parse_args(argv)
    run_defaults(args, "table2", seeds=1)
    if args.steps is None and args.quick:
        args.steps = 20_000
    if args.trials < 1 or args.seeds < 1 or (args.steps is not None and args.steps < 1):
        ap.error("--trials, --seeds and --steps must be at least 1")
    from jaxbroncho.airways import LOBE_NAMES

    for lobe in args.lobes:
        if lobe not in LOBE_NAMES[1:]:
            ap.error(f"--lobes {lobe!r} unknown; use any of {', '.join(LOBE_NAMES[1:])}")
    if args.encoder is not None and not (Path(args.encoder) / "encoder").is_dir():
        ap.error(f"--encoder {args.encoder}: no encoder/ folder there (train stages 1 and 2 "
                 "into it first)")
    return args


def budget(args) -> list[str]:
    """The train arguments of a pair's PPO budget."""
    out = ["--steps", str(args.steps)] if args.steps is not None else []
    return out + (list(QUICK_TRAIN) if args.quick else [])


def source_encoder(args) -> Path:
    """The run folder whose ``encoder/`` the pairs copy (trained here when not given)."""
    if args.encoder is not None:
        return Path(args.encoder)
    run = args.root / "encoder"
    if not (run / "encoder").is_dir():
        args.root.mkdir(parents=True, exist_ok=True)
        print(f"encoder: training stages I and II on default UL5 (log {args.root}/encoder.log)",
              flush=True)
        _module("jaxbroncho.train", ["--task", "UL5", "--stage", "encoder", "--logdir",
                                     str(run)], args.root / "encoder.log")
    return run


@functools.cache
def _tree(case: str):
    from jaxbroncho.airways import get_case
    from jaxbroncho.airways.generator import generate_tree

    return generate_tree(get_case(case))[0]  # the generated tree only (no SDF bake)


def pick_task(case: str, generation: int, lobes) -> tuple[str | None, str | None]:
    """(task, None): ``LOBE:G`` in the first of ``lobes`` where ``case`` has one; else
    (None, why not)."""
    from jaxbroncho.airways import task_spec
    from jaxbroncho.airways.tasks import select_target

    why = []
    for lobe in lobes:
        try:
            select_target(_tree(case), task_spec(f"{lobe}:{generation}"))
            return f"{lobe}:{generation}", None
        except ValueError as err:
            why.append(str(err))
    return None, "; ".join(why)


def run_pair(case: str, generation: int, source: Path, args) -> dict:
    """Train the RL module on one case and generation (encoder frozen), and evaluate it;
    the row, with ``failed`` (the message) if either command failed."""
    task, missing = pick_task(case, generation, args.lobes)
    row = {**dict.fromkeys(COLUMNS), "case": case, "generation": generation, "task": task}
    if task is None:
        return {**row, "note": missing}
    run = args.root / case / f"g{generation}"
    log = args.root / case / f"g{generation}.log"
    if run.exists():  # a pair killed mid-way starts again from the copied encoder
        shutil.rmtree(run)
    run.mkdir(parents=True)
    shutil.copytree(source / "encoder", run / "encoder")
    t0 = time.perf_counter()
    try:
        trained = _module("jaxbroncho.train", ["--case", case, "--task", task, "--stage", "3",
                                               "--freeze-encoder", "--logdir", str(run),
                                               "--trials", "1", *budget(args)], log)
        train_s = time.perf_counter() - t0
        ev = _module("jaxbroncho.evaluate", [str(run), "--trials", str(args.trials), "--seeds",
                                             str(args.seeds), "--greedy-only"], log)
    except SystemExit as err:  # the command's message names its log
        return {**row, "failed": str(err)}
    return {**row, "sr": ev["sr"], "sr_std": ev["sr_std"], "na": ev["na"], "tl": ev["tl"],
            "f_max": ev["f_max_01n"], "f_avg": ev["f_avg_01n"], "train_s": round(train_s, 1),
            "env_steps": trained.get("env_steps"), "trials": args.trials, "seeds": args.seeds,
            "encoder": str(source)}


def write_tables(rows: list[dict], out: Path, args, missing: list[str] = ()) -> None:
    """``table2.csv`` and ``table2.md`` from the finished rows; ``missing``: the
    named pairs not run yet ("CASE gen G")."""
    write_csv(out / "table2.csv", rows, COLUMNS)
    gens = sorted({r["generation"] for r in rows})
    cases = [c for c in CASES if any(r["case"] == c for r in rows)]
    cell = {(r["case"], r["generation"]): r for r in rows}
    lines = ["# Table II on this simulator: transfer to other anatomies", "",
             f"Stages I and II frozen (trained on the default case's UL5), the actor and "
             "critic trained per case and target (the cell's lobe at that generation, "
             f"apical rule); SR in % over "
             f"{args.trials} trials x {args.seeds} reset seed(s)"
             f"{' (--quick: reduced budgets, not the paper claim)' if args.quick else ''}. "
             "The paper's SR (EXACT'09 scans, another simulator) in brackets; '-' where the "
             "case has no such target wide enough for the endoscope; 'failed' where the "
             "pair's command failed (its log says why; a second call runs it again).", "",
             "| case | " + " | ".join(f"gen {g}" for g in gens) + " | transfer training |",
             "|---|" + "---|" * len(gens) + "---|"]
    for c in cases:
        cells, times = [], []
        for g in gens:
            r = cell.get((c, g))
            paper = PAPER_SR[c][GENERATIONS.index(g)]
            if r is None:
                cells.append(f"({paper})")
                continue
            if r["train_s"] is not None:
                times.append(r["train_s"])
            sr = ("failed" if r.get("failed") else _fmt(r["sr"])) if r["task"] else "-"
            sr += f" {r['task'].split(':')[0]}" if r["task"] else ""
            cells.append(f"{sr} ({paper})")
        mean = f"{sum(times) / len(times) / 60:.0f} min a target" if times else "-"
        lines.append(f"| {c} | " + " | ".join(cells) + f" | {mean} |")
    lines += not_run_line(list(missing))
    lines += ["", f"The paper's transfer training took {PAPER_TRANSFER_H} h a target (an RTX "
              "4070); ours is the stage III command's wall time on this machine, compilation "
              "included.", "", "Made by `python scripts/reproduce_table2.py"
              f"{' --quick' if args.quick else ''}`; each pair's commands and log are in "
              f"`{args.root}/CASE/gG.log` (not committed); the rows in "
              f"`{args.out}/table2-rows.json`."]
    (out / "table2.md").write_text("\n".join(lines) + "\n")


def main(argv=None) -> None:
    args = parse(argv)
    path = args.out / "table2-rows.json"
    record = load_record(path)
    source, failed = None, {}  # failed: this call's failed pairs, in its tables, not kept

    def tables():
        rows = {**record, **failed}
        keys = [(c, g) for c in CASES for g in GENERATIONS]
        write_tables([rows[f"{c} g{g}"] for c, g in keys if f"{c} g{g}" in rows], args.out,
                     args, [f"{c} gen {g}" for c, g in keys if f"{c} g{g}" not in rows])

    def run(key):
        nonlocal source
        source = source or source_encoder(args)
        case, g = key.split()
        return run_pair(case, int(g[1:]), source, args)

    resume([(f"{c} g{g}", f"{c} gen {g}", args.root / c / f"g{g}.json")
            for c in args.cases for g in args.generations],
           record, path, args, run, tables,
           lambda row: f"SR {_fmt(row['sr'])}%" + (f" in {row['train_s'] / 60:.0f} min"
                                                   if row["train_s"] else
                                                   f" ({row.get('note', '')})"),
           failed)
    if not record and not failed:
        raise SystemExit(f"reproduce_table2: no finished pair in {path} or under {args.root} "
                         "among the named cases and generations")
    tables()
    names = [f"{r['case']} gen {r['generation']}" for r in failed.values()]
    print(json.dumps({"rows": len(record) + len(failed), "failed": names,
                      "csv": str(args.out / "table2.csv"), "md": str(args.out / "table2.md")}))
    if failed:  # not kept as finished: a second call runs them again
        raise SystemExit(f"reproduce_table2: {len(failed)} pair(s) failed: {', '.join(names)}")


if __name__ == "__main__":
    main()
