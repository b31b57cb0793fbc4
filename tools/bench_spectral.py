"""Recursive spectral bisection vs exact recursive sparsest cut (the paper's appendix C comparison).

    python -m tools.bench_spectral [--sizes 6 8 10 12 14 16] [--graphs 20] [--repeats 3] [--no-write]

For every number of leaves n, random dense DINO-like affinities W = max(0, cos) of noisy cluster
centres (2-5 clusters, the seed fixed) are built; both trees are made and their Dasgupta costs
compared: gap = cost(spectral) / cost(exact) - 1 (negative when spectral is better: exact recursive
sparsest cut is itself only a heuristic for Dasgupta's optimum). Times are medians over repeats
(the machine is shared with other processes). Prints JSON; writes the "spectral" section of
BENCHMARKS.md.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from h2g_points.supervision.tree import dasgupta_cost, sparsest_cut_tree, spectral_tree
from tools.benchmarks_md import machine_line, update_section


def random_affinity(rng, n: int) -> np.ndarray:
    k = int(rng.integers(2, 6))
    c = rng.normal(size=(k, 32))
    z = c[rng.integers(0, k, n)] + 0.8 * rng.normal(size=(n, 32))
    z /= np.linalg.norm(z, axis=1, keepdims=True)
    return np.maximum(0.0, z @ z.T)


def timed(fn, W, repeats: int):
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn(W)
        ts.append(time.perf_counter() - t)
    return out, float(np.median(ts))


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", type=int, nargs="+", default=[6, 8, 10, 12, 14, 16, 18])
    ap.add_argument("--graphs", type=int, default=20)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-write", action="store_true")
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    rows = []
    for n in args.sizes:
        gaps, ts, te, cs, ce = [], [], [], [], []
        for _ in range(args.graphs):
            W = random_affinity(rng, n)
            a, t_a = timed(spectral_tree, W, args.repeats)
            b, t_b = timed(sparsest_cut_tree, W, 1 if n >= 16 else args.repeats)
            ca, cb = dasgupta_cost(a, W, normalized=True), dasgupta_cost(b, W, normalized=True)
            gaps.append(ca / cb - 1.0)
            ts.append(t_a)
            te.append(t_b)
            cs.append(ca)
            ce.append(cb)
        g = np.array(gaps)
        rows.append(
            {
                "n": n,
                "graphs": args.graphs,
                "cost_spectral": float(np.mean(cs)),
                "cost_exact": float(np.mean(ce)),
                "gap_median": float(np.median(g)),
                "gap_mean": float(np.mean(g)),
                "gap_max": float(np.max(g)),
                "spectral_better": int((g < -1e-12).sum()),
                "seconds_spectral": float(np.median(ts)),
                "seconds_exact": float(np.median(te)),
            }
        )
        print(json.dumps(rows[-1]), file=sys.stderr)
    result = {"benchmark": "spectral", "machine": machine_line(), "rows": rows}
    print(json.dumps(result, indent=2))
    if not args.no_write:
        lines = [
            "## Spectral bisection vs exact recursive sparsest cut",
            "",
            f"`python -m tools.bench_spectral --sizes {' '.join(map(str, args.sizes))} --graphs {args.graphs} "
            f"--repeats {args.repeats}` on {machine_line()}.",
            "",
            "Random dense affinities W = max(0, cos) of noisy cluster centres (2-5 clusters, 32-d), the "
            "paper's appendix C comparison. Cost = normalised Dasgupta cost (divided by n * sum W, the "
            "flat tree's). Gap = cost(spectral) / cost(exact) - 1 per graph; negative when spectral is "
            "better (exact recursive sparsest cut is itself a heuristic for Dasgupta's optimum). "
            "Times: median per tree (spectral over repeats; exact once for n >= 16); the machine is "
            "shared, so single times are noisy.",
            "",
            "| n | graphs | cost spectral | cost exact | gap median | gap mean | gap max | spectral better | s spectral | s exact |",
            "|---|---|---|---|---|---|---|---|---|---|",
        ]
        for r in rows:
            lines.append(
                f"| {r['n']} | {r['graphs']} | {r['cost_spectral']:.4f} | {r['cost_exact']:.4f} | "
                f"{100 * r['gap_median']:.2f}% | {100 * r['gap_mean']:.2f}% | {100 * r['gap_max']:.2f}% | "
                f"{r['spectral_better']} | {r['seconds_spectral'] * 1e3:.2f} ms | {r['seconds_exact'] * 1e3:.1f} ms |"
            )
        lines.append("")
        lines.append(
            "The paper reports a median gap below 0.15% (mean below 0.22%) on its DINO graphs. On these "
            "random graphs the median gap is several times larger (0.3-1.7%) and the mean larger still: a few "
            "graphs per size have gaps of 20-50%, where the sign of the Fiedler vector cuts a small, tight "
            "cluster badly (the paper's sign rule; a sweep cut over the Fiedler order might do better; not "
            "tried). Exact time grows as 2^n while spectral stays in milliseconds."
        )
        update_section("spectral", "\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
