"""The shortest-path oracle: the atomic action that best follows the geodesic from any pose.

One step of look-ahead on the goal's distance field: for every heading reachable by turning
(24 of them at 15 degrees, 12 at 30), the position one forward step away is scored by its geodesic
distance (inf when the step would collide), plus a tiny cost per turn so that ties favour fewer
turns and, among equal turns, the left. The best heading decides: FORWARD when it is the current
one, else one turn towards it. Because the headings form the same absolute set after every turn,
the choice cannot flip between left and right (the oscillation of waypoint-heading followers).
STOP when the geodesic distance is within ``stop_distance`` (0.5 m, VLN-CE's oracle follower
radius; never more than the goal radius) or when no forward step from any heading gets closer.
"""

from __future__ import annotations

import math

import numpy as np

from evaluation.world.env import VLNEnv
from flowdec.actions import FORWARD_STEP_M, AtomicAction
from flowdec.errors import ConfigError

#: Metres of geodesic distance one turn "costs" when ranking headings (a tie-breaker only).
TURN_COST_M: float = 1e-3


class OracleFollower:
    """Shortest-path follower for a :class:`VLNEnv`'s current episode.

    Args:
        env: the environment (its pose, turn unit, navigation grid and goal are read each call).
        stop_distance: stop once the geodesic distance to the goal is at most this (metres);
            None gives min(0.5, goal radius).
    """

    def __init__(self, env: VLNEnv, stop_distance: float | None = None):
        if stop_distance is not None and stop_distance <= 0:
            raise ConfigError(f"stop_distance must be positive, got {stop_distance}")
        self.env = env
        self.stop_distance = stop_distance

    def _stop_distance(self) -> float:
        if self.stop_distance is not None:
            return self.stop_distance
        return min(0.5, self.env.episode.goal_radius)

    def headings(self) -> tuple[np.ndarray, np.ndarray]:
        """(offsets in turn steps, (n,) heading radians) in preference order 0, +1, -1, +2, ..."""
        unit = self.env.turn_unit
        n = 360 // unit
        order = [0]
        for k in range(1, n // 2 + 1):
            order.append(k)
            if k != n // 2:
                order.append(-k)
        offsets = np.asarray(order)
        return offsets, self.env.heading + np.radians(offsets * unit)

    def action(self) -> AtomicAction:
        """The next shortest-path action from the env's current pose."""
        env = self.env
        if env.episode is None:
            raise ConfigError("OracleFollower.action() before env.reset(episode)")
        field = env.distance_field
        here = env._pos
        d_here = float(field(here[None])[0])
        if d_here <= self._stop_distance():
            return AtomicAction.STOP
        offsets, heads = self.headings()
        steps = np.stack([-np.sin(heads), -np.cos(heads)], axis=1) * FORWARD_STEP_M
        targets = here[None] + steps
        values = field(targets, fallback=False)  # steps into the clearance margin are last
        if not np.isfinite(values).any():  # resort (only when already in the margin)
            values = field(targets)
        values[env.navgrid().blocked(targets)] = np.inf
        cost = values + TURN_COST_M * np.abs(offsets)
        best = int(np.argmin(cost))
        if not math.isfinite(values[best]) or values[best] >= d_here - 1e-6:
            return AtomicAction.STOP
        if offsets[best] == 0:
            return AtomicAction.FORWARD_25
        return AtomicAction.turn("left" if offsets[best] > 0 else "right", env.turn_unit)
