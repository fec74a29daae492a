"""Every slmpc controller against the peers on a 7-joint reach: CasADi + IPOPT NMPC,
acados SQP-RTI and a plain Taylor-LTV + OSQP MPC.

    python benchmarks/bench_peer.py [--task zigzag|chain|chain-pd] [--quick] [--duration S]
                                    [--acados-full] [--out PATH]

The code lives in :mod:`slmpc.bench.peer` (so ``slmpc bench`` runs it from an install).
"""

import os
import sys

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before NumPy loads: small matrices

from slmpc.bench.peer import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main())
