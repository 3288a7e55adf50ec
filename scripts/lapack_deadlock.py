"""Try to reproduce a deadlock of jaxlib's batched LAPACK kernels on XLA:CPU.

Standalone (jax only). A jitted ``lax.scan`` whose body makes two independent
batched linear solves, one through LU (``jnp.linalg.solve``: LAPACK
``getrf`` + ``getrs``) and one triangular (``solve_triangular``: ``trsm``),
each ``vmap``-ed over a batch of small dense systems. jaxlib's LAPACK FFI
kernels split a batch with ``ParallelBatchMap`` over XLA's intra-op thread
pool and wait for the pieces; if every thread of the pool is inside such a
kernel, waiting for pieces queued behind it on the same pool, nothing runs
again. On a 2-thread pool two independent kernels are enough.

Each attempt runs in a child process under a watchdog: the parent prints
``OK`` with the time it took or, after ``--timeout`` seconds, ``HANG`` if the
child used no CPU over 3 s (a deadlock sits idle) or ``SLOW`` if it was still
computing (a loaded machine), with the calls it finished, and kills it
(with a Python stack dump of the child first; for the native stacks attach
``gdb -p PID -batch -ex "thread apply all bt"`` to a ``--child`` run).

    python scripts/lapack_deadlock.py                      # 5 attempts
    python scripts/lapack_deadlock.py --attempts 10 --steps 64 --timeout 120
    XLA_FLAGS=--xla_cpu_multi_thread_eigen=false python scripts/lapack_deadlock.py

Prints one line per attempt and a JSON summary as the last line.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import signal
import subprocess
import sys
import time


def child(args) -> None:
    import faulthandler

    import jax
    import jax.numpy as jnp
    from jax.scipy.linalg import solve_triangular

    faulthandler.register(signal.SIGUSR1, all_threads=True)
    b, n = args.batch, args.n
    key = jax.random.PRNGKey(args.seed)
    k_a, k_t, k_r = jax.random.split(key, 3)
    # Well conditioned: diagonally dominant general and triangular systems.
    a = jax.random.normal(k_a, (b, n, n)) / n + 2.0 * jnp.eye(n)
    t = jnp.tril(jax.random.normal(k_t, (b, n, n)) / n) + 2.0 * jnp.eye(n)
    rhs = jax.random.normal(k_r, (b, n))

    def body(carry, _):
        x, y = carry
        if args.barrier:  # what was tried: a barrier around the solves' inputs
            x, y = jax.lax.optimization_barrier((x, y))
        # Two solves with no data dependence on each other inside a step
        # (unless --chain makes the second wait for the first).
        if args.solves in ("both", "lu"):
            x = jax.vmap(jnp.linalg.solve)(a, x + rhs)
        if args.chain:
            y = y + 0.0 * x
        if args.solves in ("both", "triangular"):
            y = jax.vmap(lambda m, v: solve_triangular(m, v, lower=True))(t, y + rhs)
        if args.barrier:
            x, y = jax.lax.optimization_barrier((x, y))
        return (x, y), jnp.sum(x) + jnp.sum(y)

    @jax.jit
    def run(x, y):
        return jax.lax.scan(body, (x, y), None, length=args.steps)

    t0 = time.perf_counter()
    compiled = run.lower(rhs, rhs).compile()
    compile_s = time.perf_counter() - t0
    print(f"compiled in {compile_s:.1f} s", file=sys.stderr, flush=True)
    t0 = time.perf_counter()
    for i in range(args.calls):
        (x, y), sums = compiled(rhs, rhs)
        jax.block_until_ready(sums)
        print(f"call {i + 1} done", file=sys.stderr, flush=True)
    print(json.dumps({"compile_s": round(compile_s, 2),
                      "run_s": round(time.perf_counter() - t0, 3),
                      "finite": bool(jnp.all(jnp.isfinite(sums)))}), flush=True)


def _cpu_seconds(pid: int, window: float) -> float:
    """CPU seconds (user + system, all threads) the process used in ``window`` s."""

    def ticks():
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return int(fields[11]) + int(fields[12])  # utime, stime

    before = ticks()
    time.sleep(window)
    return (ticks() - before) / os.sysconf("SC_CLK_TCK")


def attempt(args) -> dict:
    cmd = [sys.executable, os.path.abspath(__file__), "--child",
           "--batch", str(args.batch), "--n", str(args.n), "--steps", str(args.steps),
           "--calls", str(args.calls), "--seed", str(args.seed), "--solves", args.solves]
    cmd += ["--barrier"] * args.barrier + ["--chain"] * args.chain
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        out, err = proc.communicate(timeout=args.timeout)
    except subprocess.TimeoutExpired:
        # A deadlock sits idle; a slow run (a loaded machine) still burns CPU.
        cpu = _cpu_seconds(proc.pid, window=3.0)
        proc.send_signal(signal.SIGUSR1)  # faulthandler: the Python stacks, to stderr
        time.sleep(1.0)
        proc.kill()
        out, err = proc.communicate()
        done = sum(line.startswith("call ") for line in err.splitlines())
        return {"result": "HANG" if cpu < 0.05 else "SLOW",
                "seconds": round(time.perf_counter() - t0, 1), "calls_done": done,
                "cpu_s_in_3s": round(cpu, 3), "stderr_tail": err[-2000:]}
    seconds = round(time.perf_counter() - t0, 1)
    if proc.returncode != 0:
        return {"result": "ERROR", "seconds": seconds, "rc": proc.returncode,
                "stderr_tail": err[-2000:]}
    return {"result": "OK", "seconds": seconds, **json.loads(out.strip().splitlines()[-1])}


def environment() -> dict:
    import jax
    import jaxlib

    affinity = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None
    return {
        "jax": jax.__version__,
        "jaxlib": jaxlib.__version__,
        "python": platform.python_version(),
        "platform": platform.platform(),
        "cpu_count": os.cpu_count(),
        "cpus_usable": affinity,
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "devices": [str(d) for d in jax.devices()],
    }


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=128, help="systems per solve (vmap)")
    ap.add_argument("--n", type=int, default=64, help="size of each system")
    ap.add_argument("--steps", type=int, default=32, help="scan length")
    ap.add_argument("--calls", type=int, default=20, help="calls of the compiled scan")
    ap.add_argument("--attempts", type=int, default=5, help="child processes, one at a time")
    ap.add_argument("--timeout", type=float, default=120.0, help="seconds before HANG")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--solves", choices=("both", "lu", "triangular"), default="both",
                    help="both independent solves per step, or one alone (the control)")
    ap.add_argument("--barrier", action="store_true",
                    help="wrap each step's solves in lax.optimization_barrier")
    ap.add_argument("--chain", action="store_true",
                    help="make the triangular solve depend on the LU solve's result")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        child(args)
        return
    env = environment()
    print(json.dumps(env), flush=True)
    results = []
    for i in range(args.attempts):
        r = attempt(args)
        results.append(r)
        short = {k: v for k, v in r.items() if k != "stderr_tail"}
        print(f"attempt {i + 1}/{args.attempts}: {json.dumps(short)}", flush=True)
        if r["result"] != "OK" and r.get("stderr_tail"):
            print(r["stderr_tail"], flush=True)
    counts = {k: sum(r["result"] == k for r in results) for k in ("OK", "HANG", "SLOW", "ERROR")}
    print(json.dumps({**env, "batch": args.batch, "n": args.n, "steps": args.steps,
                      "calls": args.calls, "solves": args.solves, "barrier": args.barrier,
                      "chain": args.chain, "timeout_s": args.timeout,
                      **counts}))


if __name__ == "__main__":
    main()
