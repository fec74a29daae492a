"""The whole QP step against the number of joints: Coupled Torque linear, Fixed State faster.

    python benchmarks/bench_step_scaling.py [--sizes 4 8 16 32 64] [--steps 40]

The code lives in :mod:`slmpc.bench.step_scaling`.
"""

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before NumPy loads: small matrices

from slmpc.bench.step_scaling import main  # noqa: E402

if __name__ == "__main__":
    main()
