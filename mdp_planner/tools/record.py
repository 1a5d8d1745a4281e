"""The record of one drive: what the stack planned, routed and drove (no rclpy).

Written by the bringup as JSON (``--record run.json``) and read by ``render``. Times are
sim time [s], positions map frame [m], yaw [rad].
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from typing import List, Optional

from mdp_planner.core.polyline import path_length


@dataclass
class RunRecord:
    """Everything a run produced, in the JSON layout ``render`` reads."""

    map: str
    start: List[float]
    goal: List[float]
    trajectory: List[List[float]] = field(default_factory=list)   # [t, x, y, yaw, v]
    plans: List[dict] = field(default_factory=list)               # {t, points: [[x, y]]}
    routes: List[dict] = field(default_factory=list)              # {t, points: [[x, y]]}
    blockers: List[dict] = field(default_factory=list)            # {t, poses: [[x, y]], size}
    # {segment: [x0, y0, x1, y1], speed [m/s], trajectory: [[t, x, y]]}
    walkers: List[dict] = field(default_factory=list)
    walker_radius: float = 0.25                                   # [m]
    collisions: int = 0
    success: bool = False
    goal_tolerance: float = 0.3
    blocker_size: float = 0.5                                     # [m] side of a blocker box
    sim_time: float = 0.0                                         # last odometry received
    goal_time: Optional[float] = None                             # the goal was sent
    arrival_time: Optional[float] = None                          # at rest at the goal
    wall_time: float = 0.0
    events: List[str] = field(default_factory=list)
    roadmap: Optional[dict] = None                                # {nodes, edges}

    def add_pose(self, t, x, y, yaw, v, min_period=0.05):
        """Append a trajectory row unless the last one is less than ``min_period`` [s] old."""
        if self.trajectory and t - self.trajectory[-1][0] < min_period:
            return False
        self.trajectory.append([float(t), float(x), float(y), float(yaw), float(v)])
        return True

    def set_walkers(self, walkers) -> None:
        """List the walkers, ``[x0, y0, x1, y1, speed]`` each [m, m/s], with no trajectory."""
        self.walkers = [{'segment': [float(v) for v in w[:4]], 'speed': float(w[4]),
                         'trajectory': []} for w in walkers]

    def add_walker_poses(self, t, poses, min_period=0.1) -> bool:
        """Append ``[t, x, y]`` to each listed walker's trajectory from ``poses`` [[x, y, ...]].

        Skipped when the last sample is less than ``min_period`` [s] old; poses beyond the
        listed walkers are ignored.
        """
        if not self.walkers:
            return False
        first = self.walkers[0]['trajectory']
        if first and t - first[-1][0] < min_period - 1e-6:  # stamps: 10 Hz on a float clock
            return False
        for walker, pose in zip(self.walkers, poses):
            walker['trajectory'].append([float(t), round(float(pose[0]), 4),
                                         round(float(pose[1]), 4)])
        return True

    def add_path(self, kind: str, t: float, points) -> bool:
        """Append a plan or route unless it equals the previous one of that kind."""
        target = self.plans if kind == 'plan' else self.routes
        pts = [[round(float(x), 4), round(float(y), 4)] for x, y in points]
        if target and target[-1]['points'] == pts:
            return False
        target.append({'t': float(t), 'points': pts})
        return True

    def route_changes(self) -> int:
        """How often the robot was sent somewhere new: routes that leave the first plan.

        The first plan, then every route, in order; a route is republished as the robot
        advances, so it counts as a change only when its goal-side part (all but the
        robot's pose) is not the tail of the previous one.
        """
        paths = [p['points'] for p in self.plans[:1]] + [r['points'] for r in self.routes]
        changes = 0
        for prev, cur in zip(paths, paths[1:]):
            a = [tuple(p) for p in prev[1:]]
            b = [tuple(p) for p in cur[1:]]
            if b and b != a[len(a) - len(b):]:
                changes += 1
        return changes

    def drive_time(self) -> Optional[float]:
        """Sim seconds from sending the goal to resting at it; None if it never arrived."""
        if self.goal_time is None or self.arrival_time is None:
            return None
        return self.arrival_time - self.goal_time

    def summary(self) -> dict:
        """The figures the bringup prints at the end of a run."""
        first_plan = self.plans[0]['points'] if self.plans else []
        return {
            'plan length [m]': round(path_length(first_plan), 3),
            'driven length [m]': round(path_length([r[1:3] for r in self.trajectory]), 3),
            'route changes': self.route_changes(),
            'drive time [s]': (None if self.drive_time() is None
                               else round(self.drive_time(), 2)),
            'sim time [s]': round(self.sim_time, 2),
            'wall time [s]': round(self.wall_time, 2),
            'collisions': self.collisions,
            'success': self.success,
        }

    def save(self, path: str) -> None:
        """Write the record as JSON."""
        with open(path, 'w') as f:
            json.dump(asdict(self), f)

    @classmethod
    def load(cls, path: str) -> 'RunRecord':
        """Read a record written by :meth:`save`."""
        with open(path) as f:
            return cls(**json.load(f))


def format_table(rows: dict) -> str:
    """Two-column text table of ``{name: value}``."""
    width = max(len(k) for k in rows)
    lines = [f'{"":-<{width + 18}}']
    lines += [f'{k:<{width}}  {v}' for k, v in rows.items()]
    lines.append(lines[0])
    return '\n'.join(lines)
