"""The local controller's observation and action contract, shared by training and the node.

:class:`ObservationConfig` holds the one set of defaults (the shipped model's; a model file
stores its own in its metadata). ``LocalNavEnv`` trains on :func:`build_observation` and
:func:`action_to_command`, and ``controller_node`` runs on them. No gymnasium, no rclpy.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields
from typing import Optional, Sequence, Tuple

import numpy as np

from mdp_planner.core import robot
from mdp_planner.core.settings import known_fields

EXTRA = 5  # observation entries after the sectors
INVALID_BELOW = 1e-3  # [m] a reading this far under range_min is a driver's "no echo"


@dataclass(frozen=True)
class ObservationConfig:
    """How an observation is scaled; the defaults are the shipped model's settings."""

    n_sectors: int = 24
    max_target_distance: float = 1.0  # [m] target distance that reads 1
    lookahead: float = 0.6  # [m] the target: this far ahead on the route
    range_max: float = 3.5  # [m] lidar range that reads 1
    max_linear: float = robot.MAX_LINEAR_SPEED  # [m/s] linear velocity that reads 1; action scale
    max_angular: float = robot.MAX_ANGULAR_SPEED  # [rad/s] angular velocity reading 1; scale
    control_dt: float = 0.1  # [s] one action per this much time

    def __post_init__(self):
        # A model file's metadata sets these: a bad value must fail here, not as a division
        # by zero or a NaN observation at every control step.
        n = self.n_sectors
        if not isinstance(n, numbers.Integral) or isinstance(n, bool) or n < 1:
            raise ValueError(f'n_sectors must be an integer >= 1, got {n!r:.50}')
        for f in fields(self)[1:]:
            value = getattr(self, f.name)
            if not (isinstance(value, numbers.Real) and not isinstance(value, bool)
                    and math.isfinite(value) and value > 0.0):
                raise ValueError(f'{f.name} must be a finite number > 0, got {value!r:.50}')

    @property
    def size(self) -> int:
        """Length of the observation vector."""
        return self.n_sectors + EXTRA

    def to_dict(self) -> dict:
        """The settings as a plain dict (what a model file's metadata stores)."""
        return asdict(self)

    @classmethod
    def from_dict(cls, values: Optional[dict]) -> 'ObservationConfig':
        """Settings from a model's metadata: missing keys are defaults, unknown ones ignored.

        Raises ValueError for values that are not a mapping or not valid settings.
        """
        if values is not None and not isinstance(values, Mapping):
            raise ValueError(f'observation settings must be a mapping, got {values!r:.50}')
        return cls(**known_fields(cls, values or {}))

    def binner(self, angles: Sequence[float], range_min: float = 0.0) -> 'SectorBinner':
        """A :class:`SectorBinner` for beams at ``angles`` [rad, robot frame]."""
        return SectorBinner(angles, self.n_sectors, self.range_max, range_min)


DEFAULT = ObservationConfig()


def observation_bounds(n_sectors: int = DEFAULT.n_sectors) -> Tuple[np.ndarray, np.ndarray]:
    """``(low, high)`` float32 bounds of an observation with ``n_sectors`` sectors."""
    low = np.array([0.0] * (n_sectors + 1) + [-1.0] * (EXTRA - 1), dtype=np.float32)
    return low, np.ones(n_sectors + EXTRA, dtype=np.float32)


class SectorBinner:
    """Min-pool fixed beam angles into ``n_sectors`` normalised sectors.

    Layout and conventions: :func:`build_observation`.
    """

    def __init__(self, angles: Sequence[float], n_sectors: int = DEFAULT.n_sectors,
                 range_max: float = DEFAULT.range_max, range_min: float = 0.0):
        if n_sectors < 1:
            raise ValueError(f'n_sectors must be >= 1, got {n_sectors}')
        if not range_max > 0.0:
            raise ValueError(f'range_max must be > 0 m, got {range_max}')
        angles = np.asarray(angles, dtype=np.float64).ravel()
        width = 2.0 * math.pi / n_sectors
        sector = np.floor(np.mod(angles + width / 2.0, 2.0 * math.pi) / width).astype(np.int64)
        sector = np.minimum(sector, n_sectors - 1)
        self.n_sectors = n_sectors
        self.range_max = float(range_max)
        self.range_min = float(range_min)
        self._order = np.argsort(sector, kind='stable')
        counts = np.bincount(sector, minlength=n_sectors)
        self._present = counts > 0
        starts = np.cumsum(counts) - counts
        self._starts = starts[self._present]
        self.size = len(angles)

    def __call__(self, ranges) -> np.ndarray:
        """Normalised sector minima (n_sectors,) float32 in [0, 1] of one scan [m]."""
        r = np.asarray(ranges, dtype=np.float64).ravel()
        if len(r) != self.size:
            raise ValueError(f'expected {self.size} ranges, got {len(r)}')
        r = r[self._order]
        bad = np.isnan(r) | (r < self.range_min - INVALID_BELOW)
        r = np.where(bad, np.inf, r)
        out = np.ones(self.n_sectors, dtype=np.float64)
        if len(self._starts):
            mins = np.minimum.reduceat(r, self._starts)
            out[self._present] = np.minimum(mins, self.range_max) / self.range_max
        return out.astype(np.float32)


def lidar_sectors(ranges, angles, n_sectors: int = DEFAULT.n_sectors,
                  range_max: float = DEFAULT.range_max, range_min: float = 0.0) -> np.ndarray:
    """Min-pooled, normalised lidar sectors (n_sectors,) float32 of one scan.

    ``ranges`` [m] at ``angles`` [rad, robot frame]; layout and conventions as in
    :func:`build_observation`. For a fixed beam layout, reuse a :class:`SectorBinner`.
    """
    return SectorBinner(angles, n_sectors, range_max, range_min)(ranges)


def target_features(target_xy, max_target_distance: float = DEFAULT.max_target_distance):
    """``(distance / max_target_distance clipped to 1, cos bearing, sin bearing)``.

    ``target_xy`` is the target in the robot frame [m] (x forward, y left).
    """
    tx, ty = float(target_xy[0]), float(target_xy[1])
    d = math.hypot(tx, ty)
    if d < 1e-9:
        return 0.0, 1.0, 0.0
    return min(d / max_target_distance, 1.0), tx / d, ty / d


def set_target(obs: np.ndarray, target_xy, config: ObservationConfig = DEFAULT) -> np.ndarray:
    """Write the target entries of ``obs`` (in place) for ``target_xy`` [m, robot frame]."""
    n = config.n_sectors
    obs[n:n + 3] = target_features(target_xy, config.max_target_distance)
    return obs


def build_observation(ranges, angles, target_xy, v: float, omega: float,
                      config: ObservationConfig = DEFAULT, range_min: float = 0.0,
                      binner: Optional[SectorBinner] = None) -> np.ndarray:
    """The observation (n_sectors + 5,) float32 the TD3 actor reads.

    Entries ``0 .. n-1``: lidar sector k is the minimum range of the beams at angles in
    ``[k w - w/2, k w + w/2)``, ``w = 2 pi / n``, counter-clockwise from the heading (0
    ahead, n/4 left, n/2 behind), over ``range_max``; no return (inf, NaN, or below
    ``range_min`` as a driver's invalid 0) reads 1. ``n``: target distance over
    ``max_target_distance``, clipped to 1; ``n+1, n+2``: cos, sin of the target bearing
    (robot frame, 0 at zero distance); ``n+3, n+4``: ``v / max_linear`` and
    ``omega / max_angular``, clipped to [-1, 1].

    ``ranges`` [m] at ``angles`` [rad] (robot frame), ``target_xy`` [m] in the robot frame,
    ``v`` [m/s] and ``omega`` [rad/s] the current velocities, scaled as ``config`` says.
    Pass a ``binner`` built for the same angles (and ``config``) to skip rebuilding it;
    ``angles`` and ``range_min`` [m] are then not read.
    """
    if binner is None:
        binner = config.binner(angles, range_min)
    obs = np.empty(binner.n_sectors + EXTRA, dtype=np.float32)
    obs[:binner.n_sectors] = binner(ranges)
    obs[binner.n_sectors:binner.n_sectors + 3] = target_features(target_xy,
                                                                 config.max_target_distance)
    obs[-2] = min(max(v / config.max_linear, -1.0), 1.0)
    obs[-1] = min(max(omega / config.max_angular, -1.0), 1.0)
    return obs


def action_to_command(action, max_linear: float = DEFAULT.max_linear,
                      max_angular: float = DEFAULT.max_angular, allow_reverse: bool = False):
    """Map an action in [-1, 1]^2 to ``(v [m/s], omega [rad/s])`` (clipped first).

    ``omega = a1 max_angular``; ``v = (a0 + 1) / 2 max_linear`` (forward only) or, with
    ``allow_reverse``, ``v = a0 max_linear``.
    """
    a0 = min(max(float(action[0]), -1.0), 1.0)
    a1 = min(max(float(action[1]), -1.0), 1.0)
    v = a0 * max_linear if allow_reverse else 0.5 * (a0 + 1.0) * max_linear
    return v, a1 * max_angular


def command_to_action(v: float, omega: float, max_linear: float = DEFAULT.max_linear,
                      max_angular: float = DEFAULT.max_angular,
                      allow_reverse: bool = False) -> np.ndarray:
    """Inverse of :func:`action_to_command` (float32 (2,), clipped to [-1, 1])."""
    a0 = v / max_linear if allow_reverse else 2.0 * v / max_linear - 1.0
    return np.clip(np.array([a0, omega / max_angular], dtype=np.float32), -1.0, 1.0)
