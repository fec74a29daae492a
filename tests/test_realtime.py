"""slmpc.realtime without timing: the wire format, bad packets, the watchdog, the schedule.

Nothing here asserts a time measured on this machine: the schedule runs on a fake
clock, the robot's command path (:class:`RobotSide`) on made-up times, and the one
end-to-end HIL run checks outcomes (commands valid, faults counted), not deadlines.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from slmpc import robots
from slmpc.controllers import MPC
from slmpc.errors import ParameterError, UnknownKeywordError
from slmpc.realtime import (ControllerAdapter, Decoder, FakeClock, FaultPlan, Measurement, Robot, SimulatedRobot,
                            Watchdog, encode, run_loop)
from slmpc.realtime.faults import CommandLink, StallingController, garbage_packet
from slmpc.realtime.protocol import COMMAND, HEADER, HELLO, REJECT_REASONS, STATE, packet_size
from slmpc.realtime.robot import RobotSide, safe_hold
from slmpc.realtime.udp import UdpRobot, check_loopback
from slmpc.simulation import Plant

ARM = robots.inner_pd(robots.two_link(), kp=5.0, kd=1.0)
LOOPBACK = ("127.0.0.1", 9)


# -- protocol -------------------------------------------------------------------------------
@pytest.mark.parametrize("kind,count", [(STATE, 4), (COMMAND, 2), (STATE, 14)])
def test_packet_round_trip(kind, count):
    values = np.linspace(-3.0, 3.0, count)
    packet = encode(kind, 41, 123.456, values, ref=7)
    assert len(packet) == packet_size(count) == HEADER.size + 8 * count + 4
    message = Decoder(kind, count).decode(packet)
    assert (message.kind, message.seq, message.ref, message.stamp) == (kind, 41, 7, 123.456)
    np.testing.assert_array_equal(message.values, values)


def test_sequence_wraps_and_hello_resets():
    decoder = Decoder(COMMAND, 2)
    assert decoder.decode(encode(COMMAND, 2**32 - 1, 0.0, [0, 0])) is not None
    assert decoder.decode(encode(COMMAND, 0, 0.0, [0, 0])) is not None  # 2^32 wraps to 0: newer
    assert decoder.decode(encode(COMMAND, 0, 0.0, [0, 0])) is None
    assert decoder.decode(encode(HELLO, 0, 0.0)).kind == HELLO
    decoder.reset_sequence()
    assert decoder.decode(encode(COMMAND, 0, 0.0, [0, 0])) is not None


@pytest.mark.parametrize("index", range(len(REJECT_REASONS)))
def test_each_bad_packet_is_rejected_with_its_reason(index):
    rng = np.random.default_rng(index)
    u_max = np.array([3.0, 3.0])
    decoder = Decoder(COMMAND, 2, -u_max, u_max)
    previous = encode(COMMAND, 5, 0.0, [0.1, 0.2])
    assert decoder.decode(previous) is not None
    reason, packet = garbage_packet(index, previous, 2, u_max, rng)
    assert reason == REJECT_REASONS[index]
    assert decoder.decode(packet) is None
    assert dict(decoder.rejected) == {reason: 1}
    assert decoder.accepted == 1 and decoder.last_seq == 5


def test_random_bytes_never_decode():
    rng = np.random.default_rng(0)
    decoder = Decoder(COMMAND, 2)
    for size in rng.integers(0, 200, size=500):
        assert decoder.decode(rng.bytes(int(size))) is None
    assert sum(decoder.rejected.values()) == 500 and set(decoder.rejected) <= set(REJECT_REASONS)


def test_encode_errors_name_the_argument():
    with pytest.raises(ParameterError, match="kind must be one of"):
        encode(9, 0, 0.0, [1.0])
    with pytest.raises(ParameterError, match="values must be a flat array of at most 128"):
        encode(STATE, 0, 0.0, np.zeros((2, 2)))


def test_loopback_only():
    with pytest.raises(ParameterError, match="loopback only: address must be '127.0.0.1', got '0.0.0.0'"):
        check_loopback(("0.0.0.0", 5000))
    with pytest.raises(ParameterError, match="loopback only"):
        UdpRobot(("192.168.1.2", 5000), 4, 2)


# -- watchdog and the robot's command path -------------------------------------------------
def test_watchdog_fires_after_timeout_and_releases_on_valid_command():
    dog = Watchdog(0.05, start=0.0)
    assert not dog.check(0.05)
    assert dog.check(0.0501) and dog.trips == 1
    assert dog.check(1.0) and dog.trips == 1  # one trip per outage
    assert dog.feed(1.01) and not dog.check(1.02)
    assert dog.events == [(0.0501, "hold"), (1.01, "release")]
    with pytest.raises(ParameterError, match="timeout must be a finite number > 0, got -1"):
        Watchdog(-1.0)


def _side(plan=None, timeout=0.05):
    x0 = np.array([0.2, -0.3, 0.0, 0.0])
    return RobotSide(ARM, x0, timeout, start=0.0, plan=plan), x0


def test_robot_side_holds_then_releases_and_applies_only_valid_commands():
    side, x0 = _side()
    side.receive(encode(HELLO, 0, 0.0), LOOPBACK, 0.0)
    side.tick(x0, 0.0)
    x = x0.copy()
    for k in range(1, 11):  # valid commands at 100 Hz
        side.receive(encode(COMMAND, k, 0.01 * k, [0.5, 0.5]), LOOPBACK, 0.01 * k)
        np.testing.assert_array_equal(side.tick(x, 0.01 * k), [0.5, 0.5])
    x[:2] = [0.4, 0.1]
    np.testing.assert_array_equal(side.tick(x, 0.15), [0.5, 0.5])  # 50 ms after the last command: running
    held = side.tick(x, 0.1601)
    np.testing.assert_array_equal(held, [0.4, 0.1])  # inner PD at the angles of the hold
    assert side.watchdog.holding and side.hold_delays == [pytest.approx(0.0601)]
    np.testing.assert_array_equal(side.tick(x + [0.1, 0.1, 0, 0], 0.3), [0.4, 0.1])  # frozen, not tracking
    side.receive(encode(COMMAND, 3, 0.31, [0.0, 0.0]), LOOPBACK, 0.31)  # stale: still holding
    np.testing.assert_array_equal(side.tick(x, 0.31), [0.4, 0.1])
    assert side.watchdog.holding and side.decoder.rejected["stale"] == 1
    side.receive(encode(COMMAND, 11, 0.32, [0.0, 0.0]), LOOPBACK, 0.32)
    np.testing.assert_array_equal(side.tick(x, 0.32), [0.0, 0.0])
    counts = side.counts()
    assert counts["watchdog_trips"] == counts["watchdog_releases"] == 1 and counts["bad_applied"] == 0


def test_robot_side_rejects_out_of_bounds_and_foreign_packets():
    side, x0 = _side()
    side.receive(encode(COMMAND, 1, 0.0, [10.0, 0.0]), LOOPBACK, 0.0)
    side.receive(encode(COMMAND, 2, 0.0, [0.0, 0.0]), ("10.0.0.1", 9), 0.0)
    u = side.tick(x0, 0.001)
    np.testing.assert_array_equal(u, safe_hold(ARM, x0, x0))
    assert side.decoder.rejected == {"out_of_bounds": 1, "foreign": 1} and side.decoder.accepted == 0
    # waiting for a first valid command is a hold, not a trip: the watchdog arms on it
    np.testing.assert_array_equal(side.tick(x0, 5.0), safe_hold(ARM, x0, x0))
    assert side.watchdog.trips == 0 and not side.watchdog.holding


def test_torque_arm_hold_brakes_against_gravity():
    arm = robots.two_link()
    x = np.array([0.3, 0.2, 1.0, -1.0])
    u = safe_hold(arm, x, x)
    np.testing.assert_allclose(u, np.clip(arm.gravity(x[:2]) - 5.0 * x[2:], arm.u_min, arm.u_max))


def test_link_loss_bursts_and_latency():
    plan = FaultPlan.create(burst_every=1.0, burst_length=0.2, latency=0.03)
    link = CommandLink(plan, start=0.0, rng=np.random.default_rng(0))
    times = np.arange(0.0, 3.0, 0.01)
    for t in times:
        link.arrive(b"p", t)
    in_burst = ((times % 1.0) >= 0.8) & (times >= 0.2)
    assert link.lost == in_burst.sum()
    assert list(link.due(0.029)) == [] and list(link.due(0.03)) == [b"p"]
    random = CommandLink(FaultPlan.create(loss=0.25), 0.0, np.random.default_rng(1))
    for t in times:
        random.arrive(b"p", t)
    assert 0.15 * times.size < random.lost < 0.35 * times.size


def test_fault_plan_names_unknown_keys():
    with pytest.raises(UnknownKeywordError, match="did you mean 'latency'"):
        FaultPlan.create(latncy=0.1)
    with pytest.raises(ParameterError, match="probabilities in"):
        FaultPlan.create(loss=1.5)


# -- the loop on a fake clock ----------------------------------------------------------------
class _Timed:
    """A controller that takes a drawn time (on the fake clock) and counts its calls."""

    def __init__(self, clock, rng, slow_every=0, slow=0.0):
        self.clock, self.rng, self.slow_every, self.slow, self.calls = clock, rng, slow_every, slow, 0
        self.records = []

    def step(self, x, x_goal):
        self.calls += 1
        spend = self.rng.uniform(0.0, 0.006)
        if self.slow_every and self.calls % self.slow_every == 0:
            spend = self.slow
        self.clock.advance(spend)
        return np.array([float(self.calls), 0.0])

    def fallback_input(self, x=None, x_goal=None):
        return np.array([-1.0, -1.0])


class _FakeRobot:
    def __init__(self, clock):
        self.clock, self.commands = clock, []

    def read(self):
        self.clock.advance(1e-5)
        return Measurement(self.clock.now(), np.zeros(4))

    def write(self, command):
        self.clock.advance(1e-5)
        self.commands.append(np.array(command))

    def close(self):
        pass


def test_absolute_schedule_does_not_drift_over_ten_thousand_cycles():
    clock = FakeClock(start=1000.0, oversleep=5e-4, rng=np.random.default_rng(1))
    controller = _Timed(clock, np.random.default_rng(2))
    adapter = ControllerAdapter(controller, np.zeros(4), deadline=0.8, clock=clock)
    result = run_loop(adapter, _FakeRobot(clock), rate=100.0, cycles=10_000, clock=clock, start=1000.01)
    log = result.log
    k = np.arange(10_000)
    np.testing.assert_allclose(log.scheduled[: log.n], 1000.01 + 0.01 * k, rtol=0, atol=1e-9)
    jitter = log.woke[: log.n] - log.scheduled[: log.n]
    assert jitter.min() >= 0 and jitter.max() <= 5e-4  # each wake-up late by at most one oversleep
    assert abs(jitter[-1000:].mean() - jitter[:1000].mean()) < 5e-5  # ... and no growth over 10^4 cycles
    assert result.stats["late"] == result.stats["skipped"] == 0 and result.stats["cycles"] == 10_000


def test_overrun_sends_the_fallback_and_the_next_cycle_starts_on_its_slot():
    clock = FakeClock()
    controller = _Timed(clock, np.random.default_rng(0), slow_every=100, slow=0.025)
    adapter = ControllerAdapter(controller, np.zeros(4), deadline=0.8, clock=clock)
    robot = _FakeRobot(clock)
    result = run_loop(adapter, robot, rate=100.0, cycles=1000, clock=clock, start=0.01)
    log, stats = result.log, result.stats
    slow = np.flatnonzero(log.late[: log.n])
    assert slow.size == controller.calls // 100 >= 9 and stats["late"] == adapter.late_cycles == slow.size
    np.testing.assert_array_equal(log.u[slow], -1.0)  # the fallback went out
    assert np.all(log.fallback[slow])
    # a 25 ms cycle ate two more slots; the next cycle waits for the following slot
    np.testing.assert_array_equal(log.skipped[slow + 1], 2)
    grid = (log.scheduled[: log.n] - 0.01) / 0.01
    np.testing.assert_allclose(grid, np.round(grid), atol=1e-6)
    assert stats["slots"] == 1000 and stats["missed"] == 3 * slow.size


def test_adapter_ties_the_anytime_budget_to_the_period():
    mpc = MPC(ARM, solver="ga", dt=0.02, horizon=10, segments=2, population=8, generations=2, seed=0)
    ControllerAdapter(mpc, np.zeros(4), time_budget=0.005)
    assert mpc.time_budget == 0.005
    qp = MPC(ARM, solver="qp", dt=0.02, horizon=10, segments=2)
    with pytest.raises(TypeError, match="time_budget needs an anytime controller"):
        ControllerAdapter(qp, np.zeros(4), time_budget=0.005)
    with pytest.raises(ParameterError, match="deadline is a fraction of the period"):
        ControllerAdapter(qp, np.zeros(4), deadline=2.0)
    with pytest.raises(ParameterError, match="needs a measurement"):
        ControllerAdapter(qp, np.zeros(4)).update(0.0, 0.01)


def test_simulated_robot_closes_the_loop_on_a_fake_clock():
    clock = FakeClock()
    mpc = MPC(ARM, solver="qp", dt=0.02, horizon=20, segments=4, Q=[100, 100, 10, 10], R=0.01)
    goal = ARM.goal_state(np.array([0.3, 0.8]))
    robot = SimulatedRobot(Plant(ARM, np.array([-0.5, 0.5, 0, 0])), ARM.goal_state(np.zeros(2))[:2], clock)
    assert isinstance(robot, Robot)
    adapter = ControllerAdapter(mpc, goal, clock=clock)
    result = run_loop(adapter, robot, rate=25.0, duration=2.5, clock=clock, start=0.04)
    assert np.abs(result.log.x[result.log.n - 1, :2] - goal[:2]).max() < 0.05
    assert result.stats["late"] == 0  # the fake clock does not move while the controller runs


def test_stalling_controller_passes_through():
    clock = FakeClock()
    mpc = MPC(ARM, solver="qp", dt=0.02, horizon=10, segments=2)
    stalled = StallingController(mpc, at=1.0, stall_for=0.0, clock=clock)
    stalled.step(np.zeros(4), np.zeros(4))
    assert not stalled.stalled and stalled.records is mpc.records
    clock.advance(1.0)
    stalled.step(np.zeros(4), np.zeros(4))
    assert stalled.stalled == 1


# -- one short HIL run over loopback (outcomes, not timing) ----------------------------------
CONFIG = Path(__file__).resolve().parent.parent / "examples" / "two_link.toml"


def test_hil_argument_errors_come_before_any_process():
    from slmpc.errors import UnknownOptionError
    from slmpc.realtime.hil import run_hil

    with pytest.raises(UnknownOptionError, match="unknown fault 'stal' \\(did you mean 'stall'\\?\\)"):
        run_hil(CONFIG, faults="stal")
    with pytest.raises(ParameterError, match="rate and duration must be > 0, got -1"):
        run_hil(CONFIG, rate=-1)
    with pytest.raises(ParameterError, match="kill_at = 3.0 s is past the end of the run \\(2.0 s\\)"):
        run_hil(CONFIG, duration=2.0, faults=FaultPlan.create(kill_at=3.0))
    with pytest.raises(ParameterError, match=r"spin must be >= 0 and shorter than the period \(0.01 s\), got 0.02"):
        run_hil(CONFIG, rate=100.0, spin=0.02)


def test_hil_garbage_and_stall_end_safe(tmp_path):
    pytest.importorskip("mujoco")
    from slmpc.realtime.hil import run_hil

    # the stall is 10 timeouts long, so the robot's ticks see it even when the shared CI
    # machine deschedules the robot process for a while (0.2 s once went unseen there)
    plan = FaultPlan.create(garbage=0.5, stall_at=0.6, stall_for=0.5)
    result = run_hil(CONFIG, rate=50.0, duration=2.0, solver="qp", faults=plan, timeout=0.05, fifo=None)
    outcome = result.outcome()
    assert outcome["bad_applied"] == 0
    assert set(outcome["rejected"]) <= set(REJECT_REASONS) and sum(outcome["rejected"].values()) > 0
    assert outcome["watchdog_trips"] >= 1 and outcome["recovered"] and outcome["hold_within_timeout"], outcome
    assert result.loop.stats["late"] >= 1
    paths = result.save(tmp_path)
    assert all(p.exists() for p in paths)


def test_cli_hil_json(tmp_path):
    pytest.importorskip("mujoco")
    import json

    from typer.testing import CliRunner

    from slmpc.cli import app

    res = CliRunner().invoke(app, ["hil", str(CONFIG), "--rate", "50", "--duration", "1", "--solver", "qp",
                                   "--fault", "garbage", "--out", str(tmp_path), "--spin", "1e-3", "--json"])
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout.strip().splitlines()[-1])
    assert summary["outcome"]["bad_applied"] == 0 and summary["deadlines"]["cycles"] > 0
    assert (tmp_path / "records.npz").exists() and (tmp_path / "deadlines.png").exists()
    res = CliRunner().invoke(app, ["hil", str(CONFIG), "--fault", "stal"])
    assert res.exit_code == 2 and "unknown fault 'stal'" in res.output


@pytest.mark.parametrize("spin", [0.0, 5e-3])
def test_monotonic_clock_never_wakes_before_its_deadline(spin):
    """Sleeping, or sleeping then busy-waiting the last ``spin`` seconds: the clock
    returns at its absolute deadline or after it, never before."""
    from slmpc.realtime import MonotonicClock

    clock = MonotonicClock(spin)
    for wait in (0.0, 1e-3, 2e-2):
        t = clock.now() + wait
        clock.sleep_until(t)
        assert clock.now() >= t
