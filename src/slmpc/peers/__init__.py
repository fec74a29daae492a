"""Peers: other tools' controllers behind slmpc's ``step(x, x_goal)`` interface.

They exist for comparisons (``benchmarks/bench_peer.py``): full nonlinear MPC with
CasADi + IPOPT (:class:`CasadiNMPC`), acados's real-time iteration
(:class:`AcadosRTI`) and a plain Taylor-LTV MPC with OSQP (:class:`OsqpLTV`). They
need the ``bench`` extra (``pip install '.[bench]'``), acados its own install
(:func:`slmpc.peers.acados_rti.install_acados`); ``import slmpc.peers`` itself needs
nothing beyond slmpc, the peer's package is imported when a peer is built.
"""

from __future__ import annotations

__all__ = ["AcadosRTI", "CasadiNMPC", "OsqpLTV", "acados_residual", "casadi_dynamics"]

_HOMES = {"CasadiNMPC": "casadi_nmpc", "casadi_dynamics": "casadi_nmpc", "AcadosRTI": "acados_rti",
          "acados_residual": "acados_rti", "OsqpLTV": "osqp_ltv"}


def __getattr__(name):
    if name in _HOMES:
        import importlib

        return getattr(importlib.import_module(f".{_HOMES[name]}", __name__), name)
    raise AttributeError(f"module 'slmpc.peers' has no attribute {name!r}")
