"""
Tracking a joint trajectory: predicting along the reference
===========================================================

Section 3.4's controller (a low-gain joint PD whose setpoint Coupled-Torque MPC chooses,
here with the exact QP) on the two-link arm, following a sinusoid. Given the
:class:`slmpc.Reference` itself, the MPC predicts along it over its horizon, with the
input that follows it; given only the reference's current point as a fixed goal each
step (``preview=False``, what a goal-regulating MPC does), it lags behind.
"""

import matplotlib.pyplot as plt
import numpy as np

import slmpc

arm = slmpc.robots.two_link(m=[1.0, 1.0], l=[1.0, 1.0], friction=0.1)
model = slmpc.robots.inner_pd(arm, kp=5.0, kd=1.0)
ref = slmpc.Reference.sine(center=[0.3, 0.8], amplitude=[0.4, 0.3], frequency=0.2, duration=6.0)
x0 = model.goal_state(ref.positions([0.0])[0])

runs = {}
for label, preview in (("along the reference", True), ("current point as the goal", False)):
    mpc = slmpc.MPC(model, linearization="coupled_torque", solver="qp", dt=0.02, horizon=25, segments=5,
                    Q=[100, 100, 10, 10], R=0.01, u_min=-3.14, u_max=3.14)
    runs[label] = slmpc.simulate(model, mpc, x0, ref, 6.0, preview=preview, tracking_after=2.0)

fig, axes = plt.subplots(1, 2, figsize=(9, 3.2), sharex=True)
t = runs["along the reference"].t
for j, ax in enumerate(axes):
    ax.plot(t, ref.positions(t)[:, j], "k--", lw=1.0, label="reference")
    for label, run in runs.items():
        ax.plot(run.t, run.x[:, j], label=label)
    ax.set(xlabel="t [s]", ylabel=f"q{j + 1} [rad]")
axes[0].legend(fontsize=8)
fig.tight_layout()

for label, run in runs.items():
    err = run.tracking_error(2.0)
    print(f"{label}: RMS {err['rms']:.4f} rad, max {err['max']:.4f} rad (t >= 2 s)")
