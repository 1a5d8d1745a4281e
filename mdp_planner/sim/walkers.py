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
        # Plain floats: a handful of walkers step faster in Python than through numpy
        # (this runs every physics step). Per walker: x0, y0, dx, dy, length [m], speed.
        self._paths = [(x0, y0, x1 - x0, y1 - y0, math.hypot(x1 - x0, y1 - y0), v)
                       for x0, y0, x1, y1, v in self.specs.tolist()]
        start = (np.zeros(len(self)) if travelled is None
                 else np.asarray(travelled, np.float64).reshape(len(self)))
        self._s = [s % (2.0 * p[4]) if p[4] > 0.0 else 0.0
                   for s, p in zip(start.tolist(), self._paths)]
        self._xy = [self._at(p, s) for p, s in zip(self._paths, self._s)]
        self._waiting = [False] * len(self)

    def __len__(self) -> int:
        return len(self.specs)

    @staticmethod
    def _at(path, s: float):
        x0, y0, dx, dy, length, _ = path
        if length == 0.0:
            return x0, y0  # a walker given on a point stands there
        f = (s if s <= length else 2.0 * length - s) / length
        return x0 + dx * f, y0 + dy * f

    @property
    def xy(self) -> np.ndarray:
        """Current positions (N, 2) [m], map frame."""
        return np.array(self._xy, dtype=np.float64).reshape(-1, 2)

    @property
    def travelled(self) -> np.ndarray:
        """Distance (N,) [m] each has walked along its back-and-forth path, wrapped."""
        return np.array(self._s, dtype=np.float64)

    @property
    def waiting(self) -> np.ndarray:
        """(N,) bool: held still in the last step, the robot in its way."""
        return np.array(self._waiting, dtype=bool)

    @property
    def poses(self) -> np.ndarray:
        """Current x, y [m] and heading of the walk [rad] (N, 3), map frame."""
        out = np.zeros((len(self), 3))
        for i, ((x, y), (_, _, dx, dy, length, _), s) in enumerate(
                zip(self._xy, self._paths, self._s)):
            heading = math.atan2(dy, dx) + (math.pi if s > length else 0.0)
            out[i] = x, y, math.atan2(math.sin(heading), math.cos(heading))
        return out

    def clearance(self, x: float, y: float, radius: float) -> float:
        """Distance [m] from a circle of ``radius`` at (x, y) to the nearest walker (inf: none)."""
        if not self._xy:
            return math.inf
        return min(math.hypot(wx - x, wy - y) for wx, wy in self._xy) - self.radius - radius

    def step(self, dt: float, x: float, y: float, robot_radius: float) -> float:
        """Walk ``dt`` [s] unless the robot (a circle at (x, y)) is in the way.

        A walker holds still when its next position would be within ``WAIT_MARGIN`` of the
        robot's surface and nearer to it than now (walking away is always allowed).
        Returns the largest distance [m] a walker moved.
        """
        reach = self.radius + robot_radius + WAIT_MARGIN
        moved = 0.0
        for i, path in enumerate(self._paths):
            length = path[4]
            if length == 0.0:
                continue
            s = self._s[i] + path[5] * dt
            if s >= 2.0 * length:
                s %= 2.0 * length
            nx, ny = self._at(path, s)
            px, py = self._xy[i]
            d_next = math.hypot(nx - x, ny - y)
            wait = d_next < reach and d_next < math.hypot(px - x, py - y)
            self._waiting[i] = wait
            if not wait:
                self._s[i] = s
                self._xy[i] = nx, ny
                moved = max(moved, math.hypot(nx - px, ny - py))
        return moved
