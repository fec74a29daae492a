"""Faults to inject into a hardware-in-the-loop run, and the pieces that inject them.

- packet loss, random (each command dropped with probability ``loss``) and in bursts
  (everything dropped for ``burst_length`` seconds every ``burst_every`` seconds), and
  added latency: a :class:`CommandLink` on the robot's receiving side emulates the
  network;
- a controller that stalls (``stall_for`` seconds once, at ``stall_at``):
  :class:`StallingController`;
- a killed controller process (``kill_at``): the HIL runner kills the process;
- garbage packets (``garbage``: probability per cycle): :func:`garbage_packet` makes one
  bad packet of each kind of :data:`~slmpc.realtime.protocol.REJECT_REASONS` in turn.
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import asdict, dataclass, fields

import numpy as np

from ..errors import ParameterError, unknown_keyword
from .protocol import COMMAND, CRC, HEADER, REJECT_REASONS, STATE, VERSION, encode

__all__ = ["FAULTS", "CommandLink", "FaultPlan", "StallingController", "garbage_packet"]


@dataclass(frozen=True)
class FaultPlan:
    """The faults of one run (all off by default). Times are seconds from the loop's start.

    Attributes
    ----------
    loss : float
        Probability that a command packet is lost.
    burst_every, burst_length : float
        A loss burst of ``burst_length`` s every ``burst_every`` s (0: none).
    latency : float
        Seconds added to each command's delivery (applied at the robot's next tick
        after it is due).
    stall_at, stall_for : float
        The controller's step blocks for ``stall_for`` s once, ``stall_at`` s in
        (``stall_at < 0``: never).
    kill_at : float
        The controller process is killed ``kill_at`` s in (``< 0``: never).
    garbage : float
        Probability per cycle of sending one garbage packet besides the command.
    seed : int
        Seed of the loss and garbage draws.
    """

    loss: float = 0.0
    burst_every: float = 0.0
    burst_length: float = 0.0
    latency: float = 0.0
    stall_at: float = -1.0
    stall_for: float = 0.2
    kill_at: float = -1.0
    garbage: float = 0.0
    seed: int = 0

    @classmethod
    def create(cls, **options) -> "FaultPlan":
        """A plan from keywords; an unknown one raises naming the closest."""
        names = [f.name for f in fields(cls)]
        for key in options:
            if key not in names:
                raise unknown_keyword("FaultPlan", key, names)
        plan = cls(**options)
        if not 0.0 <= plan.loss <= 1.0 or not 0.0 <= plan.garbage <= 1.0:
            raise ParameterError(f"loss and garbage are probabilities in [0, 1], got {plan.loss} and {plan.garbage}")
        if min(plan.burst_every, plan.burst_length, plan.latency, plan.stall_for) < 0:
            raise ParameterError("burst_every, burst_length, latency and stall_for must be >= 0")
        return plan

    def as_dict(self) -> dict:
        return asdict(self)


#: the named faults of the benchmark and ``slmpc hil --fault``
FAULTS = {
    "none": FaultPlan(),
    "loss_random": FaultPlan(loss=0.05),
    "loss_burst": FaultPlan(burst_every=2.0, burst_length=0.15),
    "latency": FaultPlan(latency=0.02),
    "stall": FaultPlan(stall_at=2.0, stall_for=0.2),
    "kill": FaultPlan(kill_at=2.0),
    "garbage": FaultPlan(garbage=0.2),
}


class CommandLink:
    """The network between controller and robot, as the robot sees it: loss and latency.

    Parameters
    ----------
    plan : FaultPlan
    start : float
        The run's start time (bursts are counted from it).
    rng : numpy.random.Generator

    Attributes
    ----------
    lost : int
        Packets dropped (random or burst).
    """

    def __init__(self, plan: FaultPlan, start: float, rng: np.random.Generator):
        self.plan, self.start, self.rng = plan, float(start), rng
        self.queue: deque = deque()
        self.lost = 0

    def arrive(self, packet: bytes, now: float) -> None:
        """A packet arrived at ``now``: drop it, or queue it for delivery."""
        p = self.plan
        in_burst = p.burst_every > 0 and (now - self.start) % p.burst_every >= p.burst_every - p.burst_length \
            and now - self.start >= p.burst_length
        if in_burst or (p.loss > 0 and self.rng.random() < p.loss):
            self.lost += 1
            return
        self.queue.append((now + p.latency, packet))

    def due(self, now: float):
        """The packets whose delivery time has come, oldest first."""
        while self.queue and self.queue[0][0] <= now:
            yield self.queue.popleft()[1]


class StallingController:
    """A controller whose step blocks once for ``stall_for`` s at ``at`` (clock time).

    The stall comes at the first step at or after ``at`` that is not the controller's
    first: a running controller stalls, so the robot has had a command to watch (on a
    loaded machine the first step can itself come after ``at``). Everything else
    (``fallback_input``, ``records``, ``model``, ...) is the wrapped controller's.
    """

    def __init__(self, controller, at: float, stall_for: float, clock):
        self._inner, self.at, self.stall_for, self.clock = controller, at, stall_for, clock
        self.stalled = 0
        self.steps = 0

    def step(self, x, x_goal):
        if not self.stalled and self.steps > 0 and self.clock.now() >= self.at:
            self.stalled = 1
            time.sleep(self.stall_for)
        self.steps += 1
        return self._inner.step(x, x_goal)

    def __getattr__(self, name):
        return getattr(self._inner, name)

    def __setattr__(self, name, value):
        if name == "time_budget":
            setattr(self._inner, name, value)
        else:
            object.__setattr__(self, name, value)


def garbage_packet(index: int, previous: bytes | None, nu: int, u_max, rng: np.random.Generator) -> tuple[str, bytes]:
    """The ``index``-th bad packet (cycling through ``REJECT_REASONS``): ``(reason, bytes)``.

    ``previous`` (the last good command sent) is replayed for ``"stale"``; ``u_max``
    (``(nu,)``) sets an ``"out_of_bounds"`` command beyond it.
    """
    reason = REJECT_REASONS[index % len(REJECT_REASONS)]
    good = encode(COMMAND, 0, time.monotonic(), np.zeros(nu))
    if reason == "short":
        return reason, rng.bytes(int(rng.integers(0, HEADER.size)))
    if reason == "bad_magic":
        return reason, b"XXXX" + good[4:]
    if reason == "bad_version":
        return reason, good[:4] + bytes([VERSION + 1]) + good[5:]
    if reason == "bad_kind":
        return reason, encode(STATE, 0, time.monotonic(), np.zeros(nu))
    if reason == "wrong_size":
        return reason, encode(COMMAND, 0, time.monotonic(), np.zeros(nu + 1))
    if reason == "bad_checksum":
        return reason, good[:-CRC.size] + bytes(b ^ 0xFF for b in good[-CRC.size:])
    if reason == "non_finite":
        return reason, encode(COMMAND, 2**31 - 1, time.monotonic(), np.full(nu, np.nan))
    if reason == "stale":
        return reason, previous if previous is not None else good
    u = np.where(np.isfinite(u_max), np.asarray(u_max, dtype=float) + 1.0, 1e300)
    return reason, encode(COMMAND, 2**31 - 1, time.monotonic(), u)


