"""Bad input to the Python API: typed errors that name the argument."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

import slmpc
from slmpc.errors import (ArgumentTypeError, NonFiniteStateError, ParameterError, ShapeError,
                          UnknownOptionError)


def _model():
    return slmpc.robots.inner_pd(slmpc.robots.two_link(), kp=5, kd=1)


@pytest.mark.parametrize("call,exc,match", [
    (lambda: slmpc.robots.two_link(m=[1, 2, 3]), ShapeError, r"m has shape \(3,\), expected \(2,\)"),
    (lambda: slmpc.robots.two_link(l=[1, -1]), ParameterError, r"l must be > 0"),
    (lambda: slmpc.robots.two_link(friction=-0.1), ParameterError, r"friction must be >= 0"),
    (lambda: slmpc.robots.two_link(lc=[2.0, 0.5]), ParameterError, r"lc must be <= l"),
    (lambda: slmpc.robots.two_link(m="heavy"), ArgumentTypeError, r"m must be an array of numbers, got str"),
    (lambda: slmpc.robots.planar_chain(0), ParameterError, r"n must be >= 1, got 0"),
    (lambda: slmpc.robots.planar_chain(2.5), ArgumentTypeError, r"n must be an integer"),
    (lambda: slmpc.robots.planar_chain(3, gravity=-9.81), ParameterError, r"gravity must be a finite number >= 0"),
    (lambda: slmpc.robots.two_link(tau_max=[1, 0]), ParameterError, r"tau_max must be > 0"),
    (lambda: slmpc.robots.inner_pd(slmpc.robots.two_link(), kp=0, kd=1), ParameterError, r"kp must be > 0"),
    (lambda: slmpc.robots.inner_pd(slmpc.robots.counterexample(), kp=1, kd=1), ArgumentTypeError,
     r"arm must be a RigidArm"),
    (lambda: slmpc.robots.inner_pd(slmpc.robots.two_link(), kp=1, kd=1, q_min=1, q_max=0), ParameterError,
     r"q_min must be <= q_max"),
    (lambda: slmpc.robots.counterexample(u_max=0), ParameterError, r"u_max must be a finite number > 0"),
    (lambda: slmpc.robots.from_factorized("A", lambda x: x, 2, 1), ParameterError, r"A must be a callable"),
    (lambda: slmpc.robots.load("two_lnk"), UnknownOptionError, r"unknown robot 'two_lnk'.*did you mean 'two_link'"),
])
def test_model_constructors_name_the_argument(call, exc, match):
    with pytest.raises(exc, match=match):
        call()


@pytest.mark.parametrize("kwargs,exc,match", [
    ({"Q": np.eye(3)}, ShapeError, r"Q has shape \(3, 3\), expected \(4,\) or \(4, 4\) for a state of dimension 4"),
    ({"R": [1.0, -1.0]}, ParameterError, r"R must be positive definite"),
    ({"Q": [[1, 2, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}, ParameterError, r"Q must be symmetric"),
    ({"Q_f": [-1, 1, 1, 1]}, ParameterError, r"Q_f must be positive semi-definite"),
    ({"horizon": 0}, ParameterError, r"horizon must be >= 1"),
    ({"segments": 30, "horizon": 25}, ParameterError, r"segments must be <= horizon \(25\)"),
    ({"dt": 0}, ParameterError, r"dt must be a finite number > 0"),
    ({"dt": "fast"}, ArgumentTypeError, r"dt must be a number, got str"),
    ({"linearization": "fixed"}, UnknownOptionError, r"unknown linearization 'fixed'.*fixed_state"),
    ({"solver": "gen"}, UnknownOptionError, r"unknown solver 'gen'"),
    ({"discretization": "exact"}, UnknownOptionError, r"unknown discretization 'exact'"),
    ({"fallback": "stop"}, UnknownOptionError, r"unknown fallback 'stop'"),
    ({"populaton": 10}, ArgumentTypeError, r"unexpected keyword argument 'populaton'.*did you mean 'population'"),
    ({"u_min": [0, 0], "u_max": [1, -1]}, ParameterError, r"u_min must be <= u_max.*index 1"),
    ({"u_min": [0, 0, 0]}, ShapeError, r"u_min has shape \(3,\), expected \(2,\)"),
])
def test_mpc_constructor_names_the_argument(kwargs, exc, match):
    with pytest.raises(exc, match=match):
        slmpc.MPC(_model(), **kwargs)


def test_step_rejects_bad_states():
    ctrl = slmpc.MPC(_model(), population=8, generations=1)
    goal = np.zeros(4)
    with pytest.raises(ShapeError, match=r"x has shape \(3,\), expected \(4,\) for a state of dimension 4"):
        ctrl.step(np.zeros(3), goal)
    with pytest.raises(NonFiniteStateError, match=r"x holds non-finite values"):
        ctrl.step(np.array([0, np.nan, 0, 0]), goal)
    with pytest.raises(ShapeError, match=r"x_goal has shape \(2,\), expected \(4,\)"):
        ctrl.step(np.zeros(4), np.zeros(2))
    with pytest.raises(ArgumentTypeError, match=r"x must be an array of numbers, got str"):
        ctrl.step("zero", goal)


def test_simulate_rejects_bad_arguments():
    model = _model()
    ctrl = slmpc.Setpoint(model, dt=0.02)
    with pytest.raises(ShapeError, match=r"x0 has shape \(2,\), expected \(4,\)"):
        slmpc.simulate(model, ctrl, np.zeros(2), np.zeros(4), 1.0)
    with pytest.raises(ParameterError, match=r"duration must be a finite number > 0"):
        slmpc.simulate(model, ctrl, np.zeros(4), np.zeros(4), -1.0)
    with pytest.raises(ArgumentTypeError, match=r"controller must have step"):
        slmpc.simulate(model, object(), np.zeros(4), np.zeros(4), 1.0)
    with pytest.raises(ArgumentTypeError, match=r"plant model must be an slmpc Model"):
        slmpc.simulate("arm", ctrl, np.zeros(4), np.zeros(4), 1.0)


def test_pd_needs_a_torque_model():
    with pytest.raises(ArgumentTypeError, match=r"use Setpoint"):
        slmpc.PD(_model(), kp=1, kd=1)


def test_errors_subclass_the_builtins():
    assert issubclass(ShapeError, ValueError) and issubclass(ArgumentTypeError, TypeError)
    assert issubclass(slmpc.SolverError, RuntimeError)
    assert issubclass(UnknownOptionError, ValueError)


def test_failed_solve_falls_back_to_a_finite_bounded_input():
    """A model whose factorization raises mid-run: the controller says so and holds."""
    calls = {"n": 0}
    base = slmpc.robots.two_link()

    def A(x):
        calls["n"] += 1
        if calls["n"] > 2:
            raise np.linalg.LinAlgError("singular mass matrix")
        return base.factorized(x)[0]

    model = slmpc.robots.from_factorized(A, lambda x: base.factorized(x)[1], 4, 2, c=lambda x: base.factorized(x)[2],
                                         partition=base.partition, u_min=-10, u_max=10)
    ctrl = slmpc.MPC(model, linearization="fixed_state", population=8, generations=2)
    u1 = ctrl.step(np.zeros(4), np.array([0.1, 0.1, 0, 0]))
    u2 = ctrl.step(np.zeros(4), np.array([0.1, 0.1, 0, 0]))
    assert ctrl.records[0].success and not ctrl.records[1].success
    assert ctrl.records[1].status == "fallback"
    assert "singular mass matrix" in ctrl.records[1].message
    np.testing.assert_array_equal(u2, u1)  # "hold" policy
    assert np.all(np.isfinite(u2)) and np.all(np.abs(u2) <= 10)


def test_finiteness_checks_see_every_entry():
    """``as_state``/``as_array``: finite entries whose sum overflows are accepted (a test by
    the sum would refuse them), and NaN, inf and an inf - inf pair are refused, without a
    NumPy warning."""
    from slmpc._validate import as_array, as_state

    big = np.array([1e308, 1e308, -1e308])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        np.testing.assert_array_equal(as_state(big, "x", 3), big)
    np.testing.assert_array_equal(as_array(big, "x_goal", (3,)), big)
    for bad in ([0.0, np.nan, 1.0], [np.inf, 0.0, 0.0], [np.inf, -np.inf, 0.0]):
        with pytest.raises(NonFiniteStateError, match="x holds non-finite values"):
            as_state(np.array(bad), "x", 3)
        with pytest.raises(ParameterError, match="x_goal must be finite"):
            as_array(bad, "x_goal", (3,))
