"""
Coupled Torque on a torque-driven chain: frozen, iterated, and in mass coordinates
==================================================================================

The thesis's Coupled Torque solves each joint apart with its coupling to the others
frozen at the step's start. On a 7-joint chain driven by torques (bounds ±150 N m,
open-loop unstable) the frozen coupling diverges, and cooperative iterations in the
model's own inputs do not reach the goal either: there the joints' torques are coupled
through the dense ``D^-1``. In the inputs whose mass matrix is the identity
(``coupling_coordinates="mass"``) one iteration a step reaches it, at about Taylor-QP's
cost. The measurements behind this are ``python benchmarks/bench_coupled.py`` and the
coupled-torque guide.
"""

import matplotlib.pyplot as plt
import numpy as np

import slmpc

n = 7
arm = slmpc.robots.planar_chain(n, m=1.0, l=0.3, lc=0.15, inertia=0.01, friction=0.1)
x0, goal = arm.goal_state(np.full(n, -0.3)), arm.goal_state(np.full(n, 0.2))
options = dict(solver="qp", dt=0.01, horizon=50, segments=10, Q=[100.0] * n + [1.0] * n, R=0.01,
               u_min=-150.0, u_max=150.0, terminal="lqr")
controllers = {
    "frozen (k = 0, the thesis's)": dict(linearization="coupled_torque"),
    "iterated, model's inputs (k = 1)": dict(linearization="coupled_torque", coupling_iterations=1),
    "iterated, mass coordinates (k = 1)": dict(linearization="coupled_torque", coupling_iterations=1,
                                               coupling_coordinates="mass"),
    "Taylor-QP": dict(linearization="taylor"),
}
fig, ax = plt.subplots(figsize=(6.4, 3.4))
for label, opts in controllers.items():
    with np.errstate(all="ignore"):  # the frozen coupling diverges
        result = slmpc.simulate(arm, slmpc.MPC(arm, **opts, **options), x0, goal, duration=3.0)
    ax.semilogy(result.t, np.maximum(result.position_error(), 1e-6), label=label,
                ls="--" if label == "Taylor-QP" else "-")
    print(f"{label}: final error {result.final_position_error:.3g} rad, cost {result.cost:.4g}")
ax.axhline(0.05, color="k", lw=0.6, ls=":")
ax.set(xlabel="t [s]", ylabel="joint-position error (norm) [rad]", ylim=(1e-4, 1e2),
       title="7-joint chain at torque level, Coupled-Torque QP")
ax.legend(fontsize=7)
fig.tight_layout()
