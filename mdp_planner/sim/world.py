"""The simulated world: a differential-drive robot with a 2-D lidar, walls, blockers, walkers.

The static world is an occupancy grid's blocked cells (:mod:`mdp_planner.sim.walls`) and
static boxes, ``wall_height`` tall on z = 0; the robot is a vertical cylinder; walkers
(:mod:`mdp_planner.sim.walkers`) are people pacing between two points. Queries go to a
geometry engine (:mod:`mdp_planner.sim.engines`). Frames: map frame x, y [m], yaw
[rad] counter-clockwise from +x; robot frame x forward, y left.
"""

from __future__ import annotations

import math
from typing import Optional, Sequence

import numpy as np

from mdp_planner.core.occupancy import OccupancyGrid
from mdp_planner.sim.engines import BulletEngine, PlanarEngine
from mdp_planner.sim.robot import TWO_PI, LidarConfig, RobotConfig, accelerate, integrate
from mdp_planner.sim.walkers import WALKER_RADIUS, Walkers
from mdp_planner.sim.walls import GridWalls, grid_boxes

CONTACT_TOLERANCE = 1e-6  # [m] signed distance counted as overlap (float noise of the queries)
CONTACT_RELEASE = 1e-3  # [m] clearance at which a contact is over (the next one counts again)
BISECTION_STEPS = 10  # a blocked step is resolved to 1/1024 of its length


class World:
    """A robot in a static world plus box blockers and walkers, stepped at ``physics_dt``.

    Parameters
    ----------
    grid : OccupancyGrid, optional
        The map; its blocked cells become the static world (merged boxes for
        ``planar``, one wall mesh for ``bullet``). Static ``boxes`` (N, 5) may be given
        instead (or as well): ``(cx, cy, sx, sy, yaw)`` [m, rad], map frame.
    robot, lidar : RobotConfig, LidarConfig
    physics_dt : float
        Fixed physics step [s].
    allow_unknown : bool
        Unknown cells are free space (default: they are walls).
    seed : int
        Seed of the lidar noise generator.
    engine : {'bullet', 'planar'}
        Geometry engine: ``'planar'`` (exact numpy geometry on merged boxes; what
        sim_node and nav_env use) or ``'bullet'`` (the pybullet reference).
    wall_height : float
        Height of walls, boxes and blockers [m].
    walkers : array-like, optional
        People walking back and forth: (N, 5) or flat ``[x0, y0, x1, y1, speed]`` per
        walker [m, m, m, m, m/s] (see :meth:`set_walkers`).

    """

    def __init__(self, grid: Optional[OccupancyGrid] = None, robot: RobotConfig = RobotConfig(),
                 lidar: LidarConfig = LidarConfig(), physics_dt: float = 0.01,
                 allow_unknown: bool = False, seed: int = 0, engine: str = 'bullet',
                 wall_height: float = 0.5, boxes: Optional[np.ndarray] = None,
                 walkers=None):
        if not (math.isfinite(physics_dt) and physics_dt > 0.0):
            raise ValueError(f'physics_dt must be > 0 s, got {physics_dt}')
        if engine not in ('bullet', 'planar'):
            raise ValueError(f"engine must be 'bullet' or 'planar', got {engine!r}")
        if wall_height < lidar.height:
            raise ValueError('wall_height must be above the lidar plane')
        self.robot = robot
        self.lidar = lidar
        self.physics_dt = float(physics_dt)
        self.allow_unknown = allow_unknown
        self.engine_name = engine
        self._engine = (BulletEngine(robot, lidar, wall_height) if engine == 'bullet'
                        else PlanarEngine(robot.radius, lidar.range_max))
        self._angles = lidar.angles
        self._full_circle = lidar.fov >= TWO_PI - 1e-9
        self._blockers = {}
        self._next_blocker = 0
        self._rng = np.random.default_rng(seed)
        self._walkers = None  # None without walkers: their per-step work is skipped
        self._walkers_moved = False  # the engine has not got their latest positions yet
        self.static_boxes = np.zeros((0, 5))
        self.set_map(grid, boxes)
        self.reset((0.0, 0.0, 0.0))
        if walkers is not None:
            self.set_walkers(walkers)

    # ------------------------------------------------------------------ setup
    def set_map(self, grid: Optional[OccupancyGrid] = None,
                boxes: Optional[np.ndarray] = None):
        """Replace the static world by the blocked cells of ``grid`` plus ``boxes`` (N, 5).

        The planar engine gets the grid as merged boxes (:func:`grid_boxes`), the bullet
        engine as one wall mesh (:class:`GridWalls`); ``static_boxes`` holds the boxes the
        engine has, ``walls`` the mesh's walls (None for planar or without a grid).
        """
        parts = [np.zeros((0, 5))]
        self.walls = None
        if grid is not None and self.engine_name == 'bullet':
            self.walls = GridWalls(grid, self.allow_unknown, seal_radius=self.robot.radius)
        elif grid is not None:
            parts.append(grid_boxes(grid, self.allow_unknown, seal_radius=self.robot.radius))
        if boxes is not None:
            parts.append(np.asarray(boxes, dtype=np.float64).reshape(-1, 5))
        self.static_boxes = np.concatenate(parts)
        self._engine.set_static(self.static_boxes, self.walls)
        self._clearance = None
        self._bound = -math.inf

    @property
    def static_bodies(self) -> int:
        """Static collision bodies: pybullet bodies (bullet) or boxes (planar)."""
        return self._engine.static_bodies

    def seed(self, seed: int):
        """Re-seed the lidar noise generator."""
        self._rng = np.random.default_rng(seed)

    def reset(self, pose: Sequence[float], seed: Optional[int] = None):
        """Put the robot at ``pose`` (x [m], y [m], yaw [rad]) at rest; time and counts restart."""
        x, y, yaw = (float(v) for v in pose)
        if not all(math.isfinite(v) for v in (x, y, yaw)):
            raise ValueError(f'pose must be finite, got {pose}')
        if seed is not None:
            self.seed(seed)
        self.x, self.y, self.yaw = x, y, math.atan2(math.sin(yaw), math.cos(yaw))
        self.v = self.omega = 0.0
        self.v_cmd = self.omega_cmd = 0.0
        self.time = 0.0
        self.steps = 0
        if self._walkers is not None:
            self.set_walkers(self._walkers.specs)  # back at their first points
        self.collisions = 0
        self.blocked = False  # the last physics step was cut short by a contact
        self.touching = False  # in contact since the last blocked step (not yet moved away)
        self._clearance = None
        self._bound = -math.inf  # a lower bound of the clearance [m], -inf when unknown

    def close(self):
        """Release the pybullet client."""
        self._engine.close()

    def __del__(self):
        try:
            self.close()
        except Exception:  # noqa: BLE001 - interpreter shutdown
            pass

    # ------------------------------------------------------------------ blockers
    def _sync_blockers(self):
        boxes = np.array(list(self._blockers.values()), dtype=np.float64).reshape(-1, 5)
        self._engine.set_blockers(boxes)
        self._clearance = None
        self._bound = -math.inf

    def add_blocker(self, x: float, y: float, yaw: float = 0.0, size=(0.3, 0.3)) -> int:
        """Add a box blocker centred at (x, y) [m], ``size`` (sx, sy) [m]; returns its id."""
        bid = self._next_blocker
        self._next_blocker += 1
        self._blockers[bid] = (float(x), float(y), float(size[0]), float(size[1]), float(yaw))
        self._sync_blockers()
        return bid

    def move_blocker(self, bid: int, x: float, y: float, yaw: float = 0.0):
        """Move blocker ``bid`` to (x, y, yaw); KeyError if there is none."""
        _, _, sx, sy, _ = self._blockers[bid]
        self._blockers[bid] = (float(x), float(y), sx, sy, float(yaw))
        self._sync_blockers()

    def remove_blocker(self, bid: int):
        """Remove blocker ``bid``; KeyError if there is none."""
        del self._blockers[bid]
        self._sync_blockers()

    def set_blockers(self, poses, size=(0.3, 0.3)) -> list:
        """Replace all blockers by one box per pose (x, y[, yaw]); returns their ids."""
        self._blockers = {}
        ids = []
        for pose in poses:
            pose = list(pose) + [0.0] * (3 - len(pose))
            bid = self._next_blocker
            self._next_blocker += 1
            self._blockers[bid] = (float(pose[0]), float(pose[1]), float(size[0]),
                                   float(size[1]), float(pose[2]))
            ids.append(bid)
        self._sync_blockers()
        return ids

    @property
    def blockers(self) -> dict:
        """Current blockers: id -> (cx, cy, sx, sy, yaw)."""
        return dict(self._blockers)

    # ------------------------------------------------------------------ walkers
    def set_walkers(self, walkers, travelled=None):
        """Replace the walkers: (N, 5) or flat ``[x0, y0, x1, y1, speed]`` [m, m/s] each.

        Each walker is an upright cylinder of radius ``WALKER_RADIUS`` walking from (x0, y0)
        to (x1, y1) and back at ``speed``, starting at its first point, or ``travelled``
        (N,) metres along that back-and-forth path. It walks through walls and blockers,
        and holds still while the robot is in its way (:class:`Walkers`). ValueError for
        a bad list (nothing changes); an empty list removes them all.
        """
        walkers = Walkers(walkers, WALKER_RADIUS, travelled)
        self._walkers = walkers if len(walkers) else None
        self._engine.set_walkers(walkers.xy, walkers.radius)
        self._walkers_moved = False
        self._clearance = None

    @property
    def walkers(self) -> np.ndarray:
        """Each walker as (N, 5) ``[x0, y0, x1, y1, speed]`` [m, m/s]."""
        return np.zeros((0, 5)) if self._walkers is None else self._walkers.specs.copy()

    @property
    def walker_poses(self) -> np.ndarray:
        """Current walker poses (N, 3): x, y [m] and heading of the walk [rad], map frame."""
        return np.zeros((0, 3)) if self._walkers is None else self._walkers.poses

    @property
    def walker_travelled(self) -> np.ndarray:
        """Distance (N,) [m] each walker has walked along its back-and-forth path (wrapped)."""
        return np.zeros(0) if self._walkers is None else self._walkers.travelled

    @property
    def walkers_waiting(self) -> np.ndarray:
        """(N,) bool: the walker held still in the last step, the robot in its way."""
        return np.zeros(0, bool) if self._walkers is None else self._walkers.waiting

    def _step_walkers(self, dt: float):
        if self._walkers.step(dt, self.x, self.y, self.robot.radius) > 0.0:
            self._walkers_moved = True
            self._clearance = None

    def _sync_walkers(self):
        # The engine gets the walkers' positions only when it is asked something: most
        # steps are decided by the conservative bound and the walkers' exact distance.
        self._engine.set_walkers(self._walkers.xy, self._walkers.radius)
        self._walkers_moved = False

    # ------------------------------------------------------------------ motion
    @property
    def pose(self):
        """Robot pose ``(x [m], y [m], yaw [rad])`` in the map frame."""
        return self.x, self.y, self.yaw

    @property
    def velocity(self):
        """Current ``(v [m/s], omega [rad/s])``."""
        return self.v, self.omega

    def clearance(self) -> float:
        """Distance [m] from the robot's surface to the nearest box (negative: overlapping).

        The bullet engine reports at most its query distance (``BulletEngine.QUERY``).
        """
        if self._clearance is None:
            if self._walkers_moved:
                self._sync_walkers()
            self._clearance = self._bound = self._engine.signed_distance(self.x, self.y)
        return self._clearance

    def set_command(self, v: float, omega: float):
        """Set the velocity command, clamped to the limits; returns the clamped pair.

        A non-finite value raises ValueError and leaves the command unchanged.
        """
        if not (math.isfinite(v) and math.isfinite(omega)):
            raise ValueError(f'command must be finite, got ({v}, {omega})')
        self.v_cmd, self.omega_cmd = self.robot.clamp(v, omega)
        return self.v_cmd, self.omega_cmd

    def step(self, duration: Optional[float] = None) -> bool:
        """Advance by ``duration`` [s] (rounded to whole physics steps; default one step).

        Every physics step the velocities move towards the command within the acceleration
        limits, then the pose follows the exact arc of the mean velocity. A step whose end
        pose would overlap something is cut short by bisection to the last overlap-free
        fraction (the robot ends touching, never inside) and both velocities drop to zero.
        Each contact counts once in ``collisions``: not again until the robot has moved
        ``CONTACT_RELEASE`` away (stopping, turning or pushing on do not start a new one).
        A robot already overlapping (a blocker dropped on it) may move only in ways that
        do not deepen the overlap. Walkers take their step first, from where the robot
        is; they never step into it, so every contact is the robot's. Returns True when
        any of the steps hit something.
        """
        n = 1 if duration is None else max(1, int(round(duration / self.physics_dt)))
        hit = False
        for _ in range(n):
            hit |= self._physics_step()
        return hit

    def _physics_step(self) -> bool:
        dt = self.physics_dt
        if self._walkers is not None:
            self._step_walkers(dt)
        v0, w0 = self.v, self.omega
        v1, w1 = accelerate(v0, w0, self.v_cmd, self.omega_cmd, self.robot, dt)
        vm, wm = 0.5 * (v0 + v1), 0.5 * (w0 + w1)
        self.steps += 1
        self.time = self.steps * dt
        if vm == 0.0:
            # A turn on the spot never changes the cylinder's overlap.
            self.yaw = math.atan2(math.sin(self.yaw + wm * dt), math.cos(self.yaw + wm * dt))
            self.v, self.omega = v1, w1
            self.blocked = False
            return False
        x, y, yaw = integrate(self.x, self.y, self.yaw, vm, wm, dt)
        travel = abs(vm) * dt  # arc length: the centre moves at most this far
        # _bound holds for the static world and blockers; walkers move, so their exact
        # distance is taken at the end pose each step.
        bound = self._bound if self._walkers is None else min(
            self._bound, self._walkers.clearance(x, y, self.robot.radius))
        if bound - travel > CONTACT_TOLERANCE:
            # Conservative advancement: too far from everything to touch it in this step.
            self.x, self.y, self.yaw = x, y, yaw
            self.v, self.omega = v1, w1
            self._bound -= travel
            self._clearance = None
            self.blocked = False
            self.touching &= bound - travel <= CONTACT_RELEASE
            return False
        if self._walkers_moved:
            self._sync_walkers()
        after = self._engine.signed_distance(x, y)
        before = self.clearance() if after < -CONTACT_TOLERANCE else after
        if self._allowed(after, before):
            self.x, self.y, self.yaw = x, y, yaw
            self.v, self.omega = v1, w1
            self._clearance = self._bound = after
            self.blocked = False
            self.touching &= after <= CONTACT_RELEASE
            return False
        # Bisect for the longest overlap-free part of the step.
        lo, hi, best = 0.0, 1.0, None
        for _ in range(BISECTION_STEPS):
            mid = 0.5 * (lo + hi)
            cand = integrate(self.x, self.y, self.yaw, vm, wm, mid * dt)
            d = self._engine.signed_distance(cand[0], cand[1])
            if self._allowed(d, before):
                lo, best = mid, (cand, d)
            else:
                hi = mid
        if best is not None:
            (self.x, self.y, self.yaw), self._clearance = best
        else:
            self._clearance = before
        self._bound = self._clearance
        self.v = self.omega = 0.0
        if not self.touching:
            self.collisions += 1
        self.blocked = self.touching = True
        return True

    @staticmethod
    def _allowed(after: float, before: float) -> bool:
        return after >= -CONTACT_TOLERANCE or after >= before

    # ------------------------------------------------------------------ lidar
    def scan(self) -> np.ndarray:
        """Lidar ranges (beams,) float32 [m] at the current pose (REP 117).

        Beam i is at ``angle_min + i * angle_increment`` counter-clockwise from the heading;
        ``+inf`` where nothing is within ``range_max``, ``range_min`` for a closer return.
        Gaussian noise (``noise_std``) comes from the seeded generator, clipped to
        ``[range_min, range_max]``.
        """
        lidar = self.lidar
        if self._walkers_moved:
            self._sync_walkers()
        r = self._engine.cast(self.x, self.y, lidar.angle_min + self.yaw,
                              lidar.angle_increment, lidar.beams, self._full_circle)
        if lidar.noise_std > 0.0:
            finite = np.isfinite(r)
            noisy = r[finite] + self._rng.normal(0.0, lidar.noise_std, int(finite.sum()))
            r[finite] = np.clip(noisy, lidar.range_min, lidar.range_max)
        np.maximum(r, lidar.range_min, out=r)
        return r.astype(np.float32)

    @property
    def scan_angles(self) -> np.ndarray:
        """Beam angles (beams,) [rad] in the robot frame."""
        return self._angles.copy()
