"""slmpc: model predictive control of robots by successive linearization.

The public API:

- :mod:`slmpc.robots`: robot models (``two_link``, ``planar_chain``, ``inner_pd``, ...)
- :class:`MPC`: the successive-linearization MPC of section 3.4
- :class:`PD`, :class:`Setpoint`: baselines with the same ``step(x, x_goal)``
- :func:`simulate`: closed-loop runs against an accurately integrated plant
- :func:`linearize`, :func:`discretize`: chapter 4's linearizations and their step
"""

from . import robots
from .controllers import MPC, PD, Setpoint, StepRecord
from .discretization import discretize
from .errors import (ArgumentTypeError, ConfigError, NonFiniteModelError, NonFiniteStateError, ParameterError,
                     ShapeError, SlmpcError, SolverError, UnknownKeywordError, UnknownOptionError)
from .linearization import linearize
from .reference import Reference
from .simulation import Plant, SimulationResult, simulate
from .solvers import SolveResult

__version__ = "0.1.0"

__all__ = ["MPC", "PD", "ArgumentTypeError", "ConfigError", "NonFiniteStateError", "ParameterError", "Plant",
           "Reference", "Setpoint", "ShapeError", "SimulationResult", "SlmpcError", "SolveResult", "SolverError", "StepRecord",
           "UnknownOptionError", "UnknownKeywordError", "NonFiniteModelError", "discretize", "linearize", "robots",
           "simulate"]
