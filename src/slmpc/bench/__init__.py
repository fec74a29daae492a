"""The benchmark suite behind ``slmpc bench`` and the scripts in ``benchmarks/``.

- :mod:`.steps`: per-step time (linearize and solve apart) of every controller on the
  two-link arm, a 7-joint arm and ``planar_chain(N)``, with the fitted exponent in N;
- :mod:`.ga`: the compiled GA against the NumPy reference, GFLOP/s, parallel speed-up;
- :mod:`.qp`: the exact QP solver's step time and the GA's gap to it;
- :mod:`.peer`: every controller against a CasADi + IPOPT nonlinear MPC (the ``bench``
  extra), and on the 7-joint chain against acados SQP-RTI and a Taylor-LTV + OSQP MPC;
- :mod:`.qp_backends`: the step QP by the batched kernel, OSQP, DAQP, PIQP and ProxQP;
- :mod:`.step_breakdown`, :mod:`.step_scaling`: where a whole QP step's time goes, and
  how it grows with the number of joints.

Results are JSON files in :func:`results_dir`. Benchmarks measure; they never assert
a time.
"""

from __future__ import annotations

from pathlib import Path


def results_dir() -> Path:
    """Where results go: ``benchmarks/results`` of a checkout run from its root, else
    ``slmpc-bench/`` in the working directory."""
    here = Path.cwd() / "benchmarks" / "results"
    return here if here.parent.is_dir() else Path.cwd() / "slmpc-bench"
