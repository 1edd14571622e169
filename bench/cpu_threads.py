"""Thread limits shared by the benchmarks: call :func:`limit_threads` before numpy, jax or sklearn load."""

from __future__ import annotations

import os


def limit_threads(n: int) -> list[int]:
    """Keep BLAS and XLA to ``n`` threads on ``n`` cores (``n <= 0``: leave every default alone).

    Returns the CPUs the process may run on afterwards. The flags alone do not do it: XLA's CPU backend
    splits a large elementwise loop into as many tasks as the process has cores (the
    ``outer_dimension_partitions`` of its fusions), whatever ``--xla_cpu_multi_thread_eigen`` says, so
    the process is also pinned to its first ``n`` CPUs. Measured on the 2-core machine, 50 boxes x 200
    points (``bench/visibility.py``): unpinned, a batch of frames ran 5-10 % faster on the two cores,
    and one frame per call took 110 us median (25 us fastest) waiting on the second core, against
    28 us (20 us) pinned."""
    if n > 0:
        for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
            os.environ[var] = str(n)
        if n == 1:
            os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_cpu_multi_thread_eigen=false").strip()
        os.sched_setaffinity(0, sorted(os.sched_getaffinity(0))[:n])
    return sorted(os.sched_getaffinity(0))
