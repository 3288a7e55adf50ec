"""The paper's Fig. 4: RL learning curves of BronchoCopilot and its four ablations.

    python scripts/fig4_curves.py                                  # Table I's full runs
    python scripts/fig4_curves.py --root runs/table1-quick --out docs/results/fig4_curves-quick.png

Reads the training scalars of the five agent variants that
``scripts/reproduce_table1.py`` trained (``ROOT/TASK/VARIANT/metrics.csv``,
written by ``python -m jaxbroncho.train``): BronchoCopilot, without vision,
without proprioception, concat fusion and sum fusion, and draws for each task
the mean return and the success rate of the training episodes (those from
resets) against env steps, each smoothed by exponential smoothing with factor
r = 0.95 as the paper's figure is (s_i = r s_{i-1} + (1 - r) x_i, s_0 = x_0;
the raw values faint behind). Tasks or variants without a finished run are
left out, and the figure says which were drawn. Writes ``--out`` (default
docs/results/fig4_curves.png).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

TASKS = ("UL5", "UR5", "LL5")
# The paper's order and names (Fig. 4's caption); the keys are Table I's method names.
VARIANTS = {"bronchocopilot": "BronchoCopilot", "wo_v": "w/o vision",
            "wo_p": "w/o proprioception", "concat": "concat fusion", "sum": "sum fusion"}
SMOOTHING = 0.95
PANELS = (("train/return", "mean episode return"),
          ("train/success_rate", "success rate (training episodes)"))


def smooth(x: np.ndarray, r: float = SMOOTHING) -> np.ndarray:
    """(T,) -> (T,): exponential smoothing, s_0 = x_0, s_i = r s_{i-1} + (1 - r) x_i.

    A NaN (an update in which no episode ended) keeps the last smoothed value; the
    leading NaNs stay NaN until the first value."""
    if not 0.0 <= r < 1.0:
        raise ValueError(f"smoothing factor must be in [0, 1), got {r}")
    out = np.full(len(x), np.nan)
    s = np.nan
    for i, v in enumerate(np.asarray(x, float)):
        if np.isfinite(v):
            s = v if not np.isfinite(s) else r * s + (1.0 - r) * v
        out[i] = s
    return out


def read_curves(path: Path) -> dict[str, np.ndarray]:
    """``metrics.csv`` -> {'env_steps': (T,), 'train/return': (T,), ...} (NaN where empty)."""
    from jaxbroncho.agents.pipeline import read_metrics

    m = read_metrics(path)
    if not m:
        raise SystemExit(f"fig4: {path} holds no logged updates")
    names = ("env_steps",) + tuple(name for name, _ in PANELS)
    missing = [n for n in names if n not in m]
    if missing:
        raise SystemExit(f"fig4: {path} has no column {', '.join(missing)}")
    return {n: m[n] for n in names}


def find_runs(root: Path, tasks, variants) -> dict[str, dict[str, Path]]:
    """{task: {variant: metrics.csv}} for the runs under ``root`` that have one."""
    return {t: {v: root / t / v / "metrics.csv" for v in variants
                if (root / t / v / "metrics.csv").exists()} for t in tasks}


def plot(curves: dict[str, dict[str, dict]], out: Path, r: float = SMOOTHING) -> None:
    """One column per task, one row per scalar of ``PANELS``; a line per variant."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = [t for t in curves if curves[t]]
    fig, axes = plt.subplots(len(PANELS), len(tasks), figsize=(4.6 * len(tasks), 6.4),
                             squeeze=False)
    colours = dict(zip(VARIANTS, plt.rcParams["axes.prop_cycle"].by_key()["color"], strict=False))
    for j, task in enumerate(tasks):
        for i, (name, label) in enumerate(PANELS):
            ax = axes[i, j]
            for variant, c in curves[task].items():
                x = c["env_steps"]
                ax.plot(x, c[name], color=colours[variant], alpha=0.2, lw=0.8)
                ax.plot(x, smooth(c[name], r), color=colours[variant], lw=1.8,
                        label=VARIANTS[variant])
            ax.set_xlabel("env steps")
            ax.set_ylabel(label)
            ax.grid(alpha=0.3)
            if name == "train/success_rate":
                ax.set_ylim(-0.02, 1.02)
            if i == 0:
                ax.set_title(task)
    axes[0, 0].legend(fontsize=8)
    fig.suptitle(f"RL learning curves (exponential smoothing r = {r})")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", default="runs/table1", help="reproduce_table1's run folders")
    ap.add_argument("--tasks", nargs="+", default=list(TASKS), choices=TASKS)
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    ap.add_argument("--smoothing", type=float, default=SMOOTHING, help="r (0.95)")
    ap.add_argument("--out", default="docs/results/fig4_curves.png")
    args = ap.parse_args(argv)
    if not 0.0 <= args.smoothing < 1.0:
        ap.error(f"--smoothing must be in [0, 1), got {args.smoothing}")
    runs = find_runs(Path(args.root), args.tasks, args.variants)
    if not any(runs.values()):
        raise SystemExit(f"fig4: no metrics.csv under {args.root}/TASK/VARIANT "
                         "(run scripts/reproduce_table1.py first)")
    curves = {t: {v: read_curves(p) for v, p in vs.items()} for t, vs in runs.items()}
    plot(curves, Path(args.out), args.smoothing)
    for t, vs in runs.items():
        left = [v for v in args.variants if v not in vs]
        print(f"fig4: {t}: {len(vs)} variants" + (f" (no run: {', '.join(left)})" if left
                                                   else ""), file=sys.stderr)
    print(f"fig4: wrote {args.out}", file=sys.stderr)


if __name__ == "__main__":
    main()
