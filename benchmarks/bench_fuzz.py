"""The fuzz targets of ``tests/adversarial`` at benchmark size: 10^6 inputs each by default (issue 12, item 6).

For every target (each decoder of the project, Hermes' hub and comm_5g's core; see
``tests/adversarial/targets.py``) it prints the rate (hostile inputs per second, the target's own time: the
mutations are not counted), the count of each exception class raised, the largest CPU time and wall time one
input took, and how many of the valid inputs interleaved with the hostile ones were lost.  An exception of a
class the module does not document, a lost valid input, or an input over 50 ms of CPU is printed and makes
the exit status 1.

Run from the repository root: ``.venv/bin/python -m benchmarks.bench_fuzz [--inputs N] [--seed S]
[--only NAME ...] [--json FILE]``
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time

from tests.adversarial.targets import TARGETS, FuzzResult, run_target

SLOW_S = 0.050


def row(r: FuzzResult) -> str:
    exc = ", ".join(f"{k} {v}" for k, v in sorted(r.exceptions.items())) or "none"
    return (
        f"{r.name:<46} {r.inputs:>9} {r.rate:>10.0f} {r.max_s * 1e3:>8.2f} {r.max_wall_s * 1e3:>9.2f} "
        f"{len(r.lost):>5}  {exc}"
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--inputs", type=int, default=1_000_000, help="hostile inputs per target (default 10^6)")
    ap.add_argument("--seed", type=int, default=20261215)
    ap.add_argument("--only", nargs="*", choices=sorted(TARGETS), help="run these targets only")
    ap.add_argument("--json", help="write the results to this file")
    args = ap.parse_args(argv)
    logging.disable(logging.CRITICAL)  # the targets' once-per-cause warnings: the counters say it all
    names = args.only or list(TARGETS)
    print(f"{args.inputs} inputs per target, seed {args.seed}")
    print(f"{'target':<46} {'inputs':>9} {'inputs/s':>10} {'max CPU':>8} {'max wall':>9} {'lost':>5}  exceptions")
    print(f"{'':<46} {'':>9} {'':>10} {'ms':>8} {'ms':>9}")
    bad = False
    out = []
    for name in names:
        t0 = time.perf_counter()
        r = run_target(TARGETS[name](args.seed), args.inputs, slow_s=SLOW_S)
        elapsed = time.perf_counter() - t0
        print(row(r), flush=True)
        print(f"{'':<4}valid inputs {r.valid}; {elapsed:.1f} s in all; counters {r.stats}", flush=True)
        for line in r.failures + r.lost[:5] + r.slow:
            print(f"{'':<4}! {line[:300]}")
        bad = bad or bool(r.failures or r.lost or r.max_s >= SLOW_S)
        out.append(
            {
                "target": r.name,
                "inputs": r.inputs,
                "rate": r.rate,
                "max_cpu_ms": r.max_s * 1e3,
                "max_wall_ms": r.max_wall_s * 1e3,
                "max_kind": r.max_kind,
                "exceptions": dict(r.exceptions),
                "valid": r.valid,
                "lost": len(r.lost),
                "failures": r.failures,
                "stats": r.stats,
                "seconds": elapsed,
            }
        )
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump(out, fh, indent=1)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
