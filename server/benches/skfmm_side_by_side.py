"""scikit-fmm on the grids of the `fmm/*` criterion benches, for side-by-side medians.

    pip install scikit-fmm numpy
    python3 server/benches/skfmm_side_by_side.py [--repeat 5]

Same grids as `rectangle_obstacle_grid(n, n, 0.2, seed = n)` in Rust (20 % random
rectangles), goal at the centre, SemExp-style masking, order 2, dx = 1. Times only the
`skfmm.distance` call. Prints one JSON line per size.
"""
import argparse
import json
import os
import sys
import time

import numpy as np
import skfmm

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests", "fixtures", "fmm"))
from grids import rectangle_obstacle_grid  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--sizes", default="480,960,2000")
    args = ap.parse_args()
    for n in [int(s) for s in args.sizes.split(",")]:
        grid = rectangle_obstacle_grid(n, n, 0.2, n)
        goal = (n // 2, n // 2)
        phi = np.ma.masked_values(grid.astype(np.float64), 0)
        phi[goal] = 0
        times = []
        for _ in range(args.repeat):
            t = time.perf_counter()
            skfmm.distance(phi, dx=1, order=2)
            times.append((time.perf_counter() - t) * 1000.0)
        times.sort()
        print(json.dumps({"bench": f"fmm/{n}", "skfmm_median_ms": times[len(times) // 2],
                          "blocked_fraction": float(1.0 - grid.mean())}))


if __name__ == "__main__":
    main()
