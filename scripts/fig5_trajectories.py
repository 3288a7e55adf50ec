"""The paper's Fig. 5: tip trajectories of BronchoCopilot and AEA against the centreline.

    python scripts/fig5_trajectories.py --runs runs/ul5-small runs/ur5-small runs/ll5-small

For each trained run (its task is read from its checkpoint) this evaluates greedy
trial 0 of the agent (``python -m jaxbroncho.evaluate RUN --trials 1 --track``) and
of AEA on the same task and reset seed (``--method aea``), each in its own process,
and draws both tip tracks over the task's reference path (front view, x-z), one
panel per task. Writes ``--out`` (default
docs/results/fig5_trajectories.png) and the tracks beside it (``--work``).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np


def evaluate(args: list[str]) -> dict:
    cmd = [sys.executable, "-m", "jaxbroncho.evaluate", *args, "--trials", "1", "--json",
           "--no-progress", "--greedy-only"]
    out = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if out.returncode != 0:
        raise SystemExit(f"fig5: {' '.join(cmd)} failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", nargs="+", required=True, help="trained run folders")
    ap.add_argument("--seed", type=int, default=1000, help="the reset seed of both")
    ap.add_argument("--out", default="docs/results/fig5_trajectories.png")
    ap.add_argument("--work", default="runs/fig5", help="folder for the tracks (.npz)")
    ap.add_argument("--replot", action="store_true",
                    help="draw the tracks already in --work again, evaluating nothing")
    args = ap.parse_args(argv)
    for r in args.runs:
        if not (Path(r) / "checkpoints").is_dir():
            raise SystemExit(f"fig5: {r} holds no checkpoints (train --logdir {r} first)")
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    panels = []
    for r in args.runs:
        name = Path(r).name
        if args.replot:
            agent, aea = (np.load(work / f"{name}-{m}.npz") for m in ("agent", "aea"))
            panels.append((str(agent["task"]) if "task" in agent else name, agent, aea))
            continue
        agent = evaluate([r, "--seed", str(args.seed), "--track", str(work / f"{name}-agent.npz")])
        task = agent["task"]
        aea = evaluate(["--method", "aea", "--task", task, "--case", agent["case"], "--seed",
                        str(args.seed), "--track", str(work / f"{name}-aea.npz")])
        panels.append((task, np.load(agent["track"]), np.load(aea["track"])))
        print(f"{task}: agent {panels[-1][1]['exit']}, AEA {panels[-1][2]['exit']}",
              file=sys.stderr)

    plot(panels, args.out)
    print(args.out)


def plot(panels, out: str) -> None:
    """One front view (x-z) per task: the centreline, both tracks, the target."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(panels), figsize=(4.5 * len(panels), 5.2), squeeze=False,
                             layout="constrained")
    for col, (task, agent, aea) in enumerate(panels):
        ax = axes[0, col]
        for k, line in enumerate(agent["lines"] * 1e3):
            ax.plot(line[:, 0], line[:, 2], color="0.6", lw=5, alpha=0.5,
                    label="reference centreline" if k == 0 else None)
        for track, label, color in ((agent, "BronchoCopilot", "C0"), (aea, "AEA", "C3")):
            tips = track["tips"] * 1e3
            ax.plot(tips[:, 0], tips[:, 2], color=color, lw=1.5,
                    label=f"{label}: {track['exit']}")
        tgt = agent["target"] * 1e3
        ax.plot(tgt[0], tgt[2], "k*", ms=12, label="target")
        ax.set(title=f"{task} (front view)", xlabel="x [mm]", ylabel="z [mm]", aspect="equal")
        ax.legend(fontsize=8, loc="upper center")
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)


if __name__ == "__main__":
    main()
