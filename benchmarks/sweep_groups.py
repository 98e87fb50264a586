"""The paper's nonlinear sine sweep (12 frequencies 1-100 Hz, 2 s each, the closed loop) in vmapped
batches of different sizes: the wall time of the whole sweep per batch size, warm (each size run once
before it is timed), and whether every grouping gives the one-batch samples to the bit.

    python benchmarks/sweep_groups.py [--sizes 12,6,4,3,1]

A vmapped closed loop steps until its busiest sample is done, so one batch of all frequencies pays
for the highest one's steps at every sample; one at a time pays the per-program overhead twelve
times. fcsjax.paper.job.SWEEP_GROUP is chosen from this.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import fcsjax  # noqa: F401  (before JAX: sizes XLA's thread pool)
from fcsjax.files.cache import cacheable_error_checks, enable_compilation_cache
from fcsjax.paper import job
from fcsjax.physics.params import Params

FREQS = np.array([1.0, 2.0, 4.0, 6.0, 8.0, 10.0, 15.0, 20.0, 30.0, 50.0, 70.0, 100.0])


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="12,6,4,3,1", help="batch sizes to time (comma-separated)")
    args = ap.parse_args(argv)
    enable_compilation_cache()
    params, reference = Params(), None
    with cacheable_error_checks():
        for size in (int(x) for x in args.sizes.split(",")):
            job.SWEEP_GROUP = size
            job.sine_sweep(params, FREQS, 0.05, 2.0)  # compile (or load) the batch program
            t = time.perf_counter()
            _, out, _, ok = job.sine_sweep(params, FREQS, 0.05, 2.0)
            wall = time.perf_counter() - t
            reference = out["theta_s"] if reference is None else reference
            same = bool(np.array_equal(out["theta_s"], reference))
            print(f"batches of {size:2d}: {wall:6.2f} s, all solved {bool(ok.all())}, samples equal to the first "
                  f"size's: {same}", flush=True)


if __name__ == "__main__":
    main()
