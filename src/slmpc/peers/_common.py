"""What the peers share: the goal's input and the fallback input of a failed step."""

from __future__ import annotations

import numpy as np

#: what a peer returns when its step fails
FALLBACKS = ("hold", "equilibrium")


class PeerInputs:
    """The goal's input and the fallback input, from ``model``, ``u_min``, ``u_max``,
    ``fallback`` and the last applied input ``_u_prev`` of the peer that mixes it in."""

    def goal_input(self, x_goal: np.ndarray) -> np.ndarray:
        """The equilibrium input of ``x_goal``, clipped to the controller's bounds."""
        return np.clip(self.model.equilibrium_input(x_goal), self.u_min, self.u_max)

    def _fallback_input(self, u_goal: np.ndarray) -> np.ndarray:
        """``"hold"``: the last input (the goal's before any); ``"equilibrium"``: the
        goal's; finite and inside the bounds either way."""
        u = self._u_prev if (self.fallback == "hold" and self._u_prev is not None) else u_goal
        u = np.where(np.isfinite(u), u, 0.0)
        return np.clip(u, np.where(np.isfinite(self.u_min), self.u_min, -1e300),
                       np.where(np.isfinite(self.u_max), self.u_max, 1e300))
