"""People walking through the world: upright cylinders pacing back and forth on a segment.

Each walker walks from its first point to its second and back at a constant speed, and
holds still while its next step would bring it within contact distance (plus
``WAIT_MARGIN``) of the robot: people do not walk into a robot, so every contact is the
robot's. Walkers ignore walls, blockers and each other (place them in free space).
Positions are map frame [m]; they advance with the physics steps, so they follow sim time.
"""

from __future__ import annotations

import math
from typing import Optional

import numpy as np

WALKER_RADIUS = 0.25  # [m] a person seen from above
WALKER_HEIGHT = 1.7  # [m]
WAIT_MARGIN = 0.05  # [m] a walker keeps this far from the robot's surface while it waits
MAX_WALKER_SPEED = 2.0  # [m/s] a brisk walk is 1.5


def check_walkers(values) -> Optional[str]:
    """Why a flat ``[x0, y0, x1, y1, speed, ...]`` walker list is invalid, or None.

    Five finite numbers per walker: two end points [m] (map frame) and a speed in
    (0, ``MAX_WALKER_SPEED``] [m/s].
    """
    values = list(values)
    if any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in values):
        return 'must be numbers'
    if len(values) % 5:
        return f'must be 5 numbers per walker [x0, y0, x1, y1, speed], got {len(values)}'
    if not all(math.isfinite(v) for v in values):
        return 'must be finite'
    for i in range(0, len(values), 5):
        if not 0.0 < values[i + 4] <= MAX_WALKER_SPEED:
            return (f'walker {i // 5}: speed {values[i + 4]} m/s is not in '
                    f'(0, {MAX_WALKER_SPEED}]')
    return None


def as_walkers(values) -> np.ndarray:
    """Walkers (N, 5) ``[x0, y0, x1, y1, speed]`` from a flat or (N, 5) list; ValueError if bad."""
    flat = np.asarray(values, dtype=np.float64).reshape(-1)
    error = check_walkers(flat.tolist())
    if error:
        raise ValueError(f'walkers {error}')
    return flat.reshape(-1, 5)


class Walkers:
    """The walkers' state: the distance each has walked along its back-and-forth path.

    Parameters
    ----------
    specs : array-like
        (N, 5) or flat: ``[x0, y0, x1, y1, speed]`` per walker [m, m, m, m, m/s].
    radius : float
        Walker radius [m].
    travelled : array-like, optional
        (N,) distance [m] each has walked already (default: all at their first point).

    """

    def __init__(self, specs, radius: float = WALKER_RADIUS, travelled=None):
        self.specs = as_walkers(specs)
        self.radius = float(radius)
        self._a = self.specs[:, 0:2]
        self._ab = self.specs[:, 2:4] - self._a
        self.length = np.hypot(self._ab[:, 0], self._ab[:, 1])
        self._period = 2.0 * self.length
        self._moves = self.length > 0.0  # a walker on a point stands
        self._safe = np.where(self._moves, self.length, 1.0)
        self.travelled = np.zeros(len(self.specs))
        if travelled is not None:
            self.travelled = self._wrap(np.asarray(travelled, np.float64).reshape(len(self)))
        self.waiting = np.zeros(len(self.specs), dtype=bool)  # held still in the last step
        self.xy = self.positions(self.travelled)

    def __len__(self) -> int:
        return len(self.specs)

    def _wrap(self, s):
        return np.where(self._moves, np.mod(s, np.where(self._moves, self._period, 1.0)), 0.0)

    def positions(self, travelled) -> np.ndarray:
        """Positions (N, 2) [m] after walking ``travelled`` (N,) [m] from the first points."""
        u = self._wrap(travelled)
        along = np.where(u <= self.length, u, self._period - u) / self._safe
        return self._a + self._ab * along[:, None]

    @property
    def poses(self) -> np.ndarray:
        """Current x, y [m] and heading of the walk [rad] (N, 3), map frame."""
        back = self.travelled > self.length
        heading = np.arctan2(self._ab[:, 1], self._ab[:, 0]) + np.where(back, math.pi, 0.0)
        return np.column_stack([self.xy, np.arctan2(np.sin(heading), np.cos(heading))])

    def clearance(self, x: float, y: float, radius: float) -> float:
        """Distance [m] from a circle of ``radius`` at (x, y) to the nearest walker (inf: none)."""
        if not len(self):
            return math.inf
        d = np.hypot(self.xy[:, 0] - x, self.xy[:, 1] - y)
        return float(d.min()) - self.radius - radius

    def step(self, dt: float, x: float, y: float, robot_radius: float) -> float:
        """Walk ``dt`` [s] unless the robot (a circle at (x, y)) is in the way.

        A walker holds still when its next position would be within ``WAIT_MARGIN`` of the
        robot's surface and nearer to it than now (walking away is always allowed).
        Returns the largest distance [m] a walker moved.
        """
        nxt = self._wrap(self.travelled + self.specs[:, 4] * dt)
        xy = self.positions(nxt)
        reach = self.radius + robot_radius + WAIT_MARGIN
        d_now = np.hypot(self.xy[:, 0] - x, self.xy[:, 1] - y)
        d_next = np.hypot(xy[:, 0] - x, xy[:, 1] - y)
        self.waiting = (d_next < reach) & (d_next < d_now)
        go = ~self.waiting
        self.travelled = np.where(go, nxt, self.travelled)
        moved = np.hypot(*(xy - self.xy)[go].T)
        self.xy = np.where(go[:, None], xy, self.xy)
        return float(moved.max()) if len(moved) else 0.0
