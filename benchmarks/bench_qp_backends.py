"""The condensed step QP solved by each QP package (batched, OSQP, DAQP, PIQP, ProxQP).

    python benchmarks/bench_qp_backends.py [--passes N] [--steps N] [--tasks ...] [--output PATH]

Median and p99 time per step QP, accuracy against a certified optimum, and GFLOP/s of
the step (condensing + solve); writes benchmarks/results/qp_backends.json. The code
lives in :mod:`slmpc.bench.qp_backends`.
"""

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before NumPy loads: small matrices
os.environ.setdefault("OMP_NUM_THREADS", "1")  # PIQP and ProxQP on one thread, like the others

from slmpc.bench.qp_backends import main  # noqa: E402

if __name__ == "__main__":
    main()
