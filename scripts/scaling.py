"""Training throughput and memory against the env batch: ``bench train`` at each batch.

    python scripts/scaling.py                        # batches 256 ... 8192, one device
    python scripts/scaling.py --batches 64 128 --devices 2 --out runs/scaling-2dev.json

Each batch runs ``python -m jaxbroncho.bench train --batch B --steps S --json`` in
its own process (``--devices D`` splits the CPU into D host devices for it), so
that its peak resident memory is its own (``getrusage`` of the children: their
running maximum, which is the latest child's while the batches increase). Prints
a Markdown table (batch, env-steps/s with the update, seconds per update,
compile, peak memory, and the memory each further environment adds over the
previous batch) and writes the JSON lines to ``--out``.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path


def run_one(batch: int, steps: int, devices: int) -> dict:
    env = dict(os.environ)
    if devices > 1:
        env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") +
                            f" --xla_force_host_platform_device_count={devices}").strip()
    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-m", "jaxbroncho.bench", "train", "--batch",
                             str(batch), "--steps", str(steps), "--json"], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    out, err = proc.communicate()
    # The largest peak of the children so far: this child's, as batches increase.
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode != 0:
        raise SystemExit(f"scaling: batch {batch} failed ({proc.returncode}):\n{err[-3000:]}")
    row = json.loads(out.strip().splitlines()[-1])
    row.update(peak_rss_gb=round(usage.ru_maxrss / 2**20, 2),
               wall_s=round(time.perf_counter() - t0, 1), host_devices=devices)
    return row


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batches", type=int, nargs="+",
                    default=[256, 512, 1024, 2048, 4096, 8192])
    ap.add_argument("--steps", type=int, default=1, help="timed PPO updates per batch")
    ap.add_argument("--devices", type=int, default=1, help="host devices (XLA_FLAGS)")
    ap.add_argument("--out", default="runs/scaling.json")
    args = ap.parse_args(argv)
    if sorted(args.batches) != args.batches or len(set(args.batches)) != len(args.batches):
        raise SystemExit("scaling: --batches must be increasing (the peak memory of the "
                         "children is a running maximum)")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    rows = []
    with open(args.out, "w") as f:
        for b in args.batches:
            row = run_one(b, args.steps, args.devices)
            rows.append(row)
            f.write(json.dumps(row) + "\n")
            f.flush()
            print(f"batch {b}: {row['per_s']:.0f} env-steps/s, {row['peak_rss_gb']} GB",
                  file=sys.stderr)
    print("| env batch | env-steps/s (update included) | s per update | compile s | "
          "peak memory GB | MB per further env |")
    print("|---|---|---|---|---|---|")
    prev = None
    for r in rows:
        per_env = "" if prev is None else (
            f"{(r['peak_rss_gb'] - prev['peak_rss_gb']) * 1024 / (r['batch'] - prev['batch']):.2f}")
        print(f"| {r['batch']} | {r['per_s']:.0f} | {r['seconds']:.1f} | {r['compile_s']:.0f} | "
              f"{r['peak_rss_gb']} | {per_env} |")
        prev = r


if __name__ == "__main__":
    main()
