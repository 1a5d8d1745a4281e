"""``LocalNavEnv``: a gymnasium environment for learning local control towards a target.

The robot, lidar and motion are :class:`~mdp_planner.sim.world.World`'s (as in
``sim_node``), on the ``planar`` numpy geometry engine by default. Observation and action
are :mod:`mdp_planner.core.observation`'s, the contract ``controller_node`` runs on.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from scipy import ndimage

from mdp_planner.core.observation import (DEFAULT, ObservationConfig, action_to_command,
                                          build_observation, observation_bounds)
from mdp_planner.core.occupancy import OccupancyGrid
from mdp_planner.sim.obstacles import KINDS, WALKER_MIN_WAY, make_layout, place_walkers
from mdp_planner.sim.walkers import WALKER_RADIUS
from mdp_planner.sim.world import LidarConfig, RobotConfig, World

DIFFICULTIES = KINDS + ('mixed', 'curriculum')


# ---------------------------------------------------------------------- environment
@dataclass(frozen=True)
class RewardConfig:
    """Reward weights of the per-step reward.

    One step's reward::

        progress * (d_before - d_after)          # metres gained towards the target
        + time                                   # a small cost per step
        + proximity * max(0, 1 - c / safe)       # c: robot surface to nearest obstacle [m]
        + goal       on reaching the target      # d <= goal_radius: terminated
        + collision  on a contact                # the step was blocked: terminated
    """

    progress: float = 10.0  # per metre of distance gained
    time: float = -0.01  # per step
    proximity: float = -0.2  # per step at contact, fading to 0 at ``safe``
    safe: float = 0.25  # [m] surface clearance below which proximity applies
    goal: float = 20.0
    collision: float = -20.0


class LocalNavEnv(gym.Env):
    """Drive a differential-drive robot to a target a few metres away.

    Observation: :func:`~mdp_planner.core.observation.build_observation` scaled by the
    robot's limits and the lidar's range (:attr:`obs_config`); action in [-1, 1]^2 through
    :func:`~mdp_planner.core.observation.action_to_command`, one per ``control_dt`` s. The
    physics step is ``physics_dt`` (sim_node: 0.01 s). Reward: :class:`RewardConfig`;
    truncated after ``max_steps`` steps. ``info`` always carries ``is_success``,
    ``collision``, ``distance`` [m] and ``kind`` (the layout).

    Scenes: ``difficulty`` one of ``empty``, ``cluttered``, ``corridors``, ``doors``,
    ``walkers`` (:mod:`mdp_planner.sim.obstacles`; ``walkers`` puts 1 to ``max_walkers``
    people across the way from start to target, :func:`place_walkers`, at least
    ``WALKER_MIN_WAY`` apart), ``mixed``
    (over those five: uniform, or by the weights of ``mix``, e.g. ``{'walkers': 2,
    'doors': 1}``) or ``curriculum`` (``curriculum_level`` in [0, 1], settable
    at run time, e.g. ``vec_env.set_attr('curriculum_level', 0.5)``, shifts the mix from
    empty to doors and walkers and raises clutter density and target distance); or a
    given ``grid`` (e.g. a real map). ``info["walkers"]`` lists the episode's walkers
    (N, 5) ``[x0, y0, x1, y1, speed]`` [m, m/s].
    Start and target are drawn in free space with ``spawn_clearance``, in one connected
    component of the space the robot fits through, ``target_distance`` apart.
    """

    metadata = {'render_modes': ['rgb_array'], 'render_fps': 10}

    def __init__(self, difficulty: str = 'mixed', grid: Optional[OccupancyGrid] = None,
                 n_sectors: int = DEFAULT.n_sectors, control_dt: float = DEFAULT.control_dt,
                 max_steps: int = 400,
                 target_distance=(1.0, 4.0), goal_radius: float = 0.2,
                 spawn_clearance: float = 0.3, allow_reverse: bool = False,
                 robot: RobotConfig = RobotConfig(), lidar: LidarConfig = LidarConfig(),
                 reward: RewardConfig = RewardConfig(), physics_dt: float = 0.02,
                 max_target_distance: float = DEFAULT.max_target_distance,
                 curriculum_level: float = 0.0, allow_unknown: bool = False,
                 engine: str = 'planar', render_mode: Optional[str] = None,
                 max_walkers: int = 3, mix: Optional[dict] = None):
        if grid is None and difficulty not in DIFFICULTIES:
            raise ValueError(f'difficulty must be one of {DIFFICULTIES}, got {difficulty!r}')
        if render_mode is not None and render_mode not in self.metadata['render_modes']:
            raise ValueError(f'render_mode must be None or rgb_array, got {render_mode!r}')
        if not 0.0 < target_distance[0] <= target_distance[1]:
            raise ValueError(f'target_distance must be 0 < min <= max, got {target_distance}')
        self.difficulty = difficulty if grid is None else 'grid'
        self.control_dt = float(control_dt)
        self.max_steps = int(max_steps)
        self.target_distance = (float(target_distance[0]), float(target_distance[1]))
        self.goal_radius = float(goal_radius)
        self.spawn_clearance = float(spawn_clearance)
        self.allow_reverse = bool(allow_reverse)
        self.robot = robot
        self.lidar = lidar
        self.reward_config = reward
        self.curriculum_level = float(curriculum_level)
        self.allow_unknown = allow_unknown
        self.render_mode = render_mode
        self.max_walkers = int(max_walkers)
        weights = np.array([float((mix or {}).get(k, 0.0 if mix else 1.0)) for k in KINDS])
        if mix and (set(mix) - set(KINDS) or weights.min() < 0.0 or weights.sum() <= 0.0):
            raise ValueError(f'mix must weigh some of {KINDS} (>= 0), got {mix!r}')
        self._mix = weights / weights.sum()
        self._walkers = (np.zeros((0, 5)), np.zeros(0))
        self.world = World(None, robot, lidar, physics_dt=physics_dt,
                           allow_unknown=allow_unknown, engine=engine)
        self.obs_config = ObservationConfig(
            n_sectors=int(n_sectors), max_target_distance=float(max_target_distance),
            range_max=lidar.range_max, max_linear=robot.max_linear,
            max_angular=robot.max_angular, control_dt=self.control_dt)
        self.binner = self.obs_config.binner(lidar.angles, lidar.range_min)
        low, high = observation_bounds(self.obs_config.n_sectors)
        self.observation_space = spaces.Box(low=low, high=high, dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self._fixed = None
        if grid is not None:
            self._fixed = self._prepare(grid, None)
            self.world.set_map(grid)
        self.grid = grid
        self.kind = self.difficulty
        self.target = np.zeros(2)
        self._ranges = None
        self._steps = 0
        self._distance = 0.0

    # ------------------------------------------------------------------ scenes
    def _prepare(self, grid: OccupancyGrid, split):
        """Spawnable cells and the connected components of the space the robot fits in."""
        clearance = grid.clearance(self.allow_unknown)
        fits = clearance > self.robot.radius + grid.resolution
        labels, _ = ndimage.label(fits, structure=np.ones((3, 3), bool))
        spawn = np.flatnonzero((clearance >= self.spawn_clearance).ravel())
        points = grid.cell_to_world(np.stack([spawn % grid.width, spawn // grid.width], 1))
        return dict(grid=grid, labels=labels.ravel()[spawn], points=points, split=split)

    def _pick_kind(self) -> str:
        if self.difficulty in KINDS:
            return self.difficulty
        if self.difficulty == 'mixed':
            return KINDS[int(self.np_random.choice(len(KINDS), p=self._mix))]
        # Curriculum: level 0 is all empty; by level 1 the mix is mostly doors, corridors
        # and walkers.
        level = float(np.clip(self.curriculum_level, 0.0, 1.0))
        weights = np.array([1.0 - level, 0.5 + level, level, 1.5 * level, level])
        if level == 0.0:
            weights = np.array([1.0, 0.0, 0.0, 0.0, 0.0])
        return KINDS[int(self.np_random.choice(len(KINDS), p=weights / weights.sum()))]

    def _sample(self, scene) -> bool:
        """Draw start and target in ``scene``; False if the scene has no valid pair."""
        rng = self.np_random
        points, labels = scene['points'], scene['labels']
        if len(points) < 2:
            return False
        lo, hi = self.target_distance
        if self.difficulty == 'curriculum' and self._fixed is None:
            hi = lo + (hi - lo) * max(0.25, float(np.clip(self.curriculum_level, 0.0, 1.0)))
        if self.kind == 'walkers':  # room for people to cross between start and target
            lo = max(lo, min(hi, WALKER_MIN_WAY))
        split = scene['split']
        for _ in range(20):
            i = int(rng.integers(len(points)))
            d = np.hypot(*(points - points[i]).T)
            ok = (labels == labels[i]) & (d >= lo) & (d <= hi)
            if split is not None:
                axis, pos = split
                ok &= np.sign(points[:, axis] - pos) != np.sign(points[i, axis] - pos)
            cand = np.flatnonzero(ok)
            if len(cand):
                j = int(cand[rng.integers(len(cand))])
                self._start = (float(points[i, 0]), float(points[i, 1]),
                               float(rng.uniform(-math.pi, math.pi)))
                self.target = points[j].astype(np.float64)
                return True
        return False

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: Optional[int] = None, options: Optional[dict] = None):
        """Start an episode: new scene (unless a grid was given), start pose and target."""
        super().reset(seed=seed)
        for _ in range(100):
            if self._fixed is not None:
                scene = self._fixed
                self.kind = 'grid'
            else:
                self.kind = self._pick_kind()
                density = 1.0
                if self.difficulty == 'curriculum':
                    density = float(np.clip(self.curriculum_level, 0.0, 1.0))
                layout = make_layout(self.kind, self.np_random, density)
                scene = self._prepare(layout.grid, layout.split)
            if not self._sample(scene):
                continue
            self._walkers = (np.zeros((0, 5)), np.zeros(0))
            if self.kind != 'walkers':
                break
            count = int(self.np_random.integers(1, max(1, self.max_walkers) + 1))
            self._walkers = place_walkers(scene['grid'], self._start, self.target,
                                          self.np_random, count)
            if len(self._walkers[0]):
                break
        else:
            raise RuntimeError('could not place a start and a target in 100 scenes')
        if self._fixed is None:
            self.grid = scene['grid']
            self.world.set_map(self.grid)
        self.world.reset(self._start, seed=int(self.np_random.integers(2**31)))
        self.world.set_walkers(*self._walkers)
        self._steps = 0
        obs = self._observe()
        self._distance = self._target_distance()
        return obs, self._info(False, False)

    def step(self, action):
        """Apply one action for ``control_dt`` s; returns the gymnasium 5-tuple."""
        v, omega = action_to_command(np.asarray(action, dtype=np.float64).ravel(),
                                     self.robot.max_linear, self.robot.max_angular,
                                     self.allow_reverse)
        self.world.set_command(v, omega)
        collision = self.world.step(self.control_dt)
        self._steps += 1
        obs = self._observe()
        before, self._distance = self._distance, self._target_distance()
        success = self._distance <= self.goal_radius and not collision
        cfg = self.reward_config
        clearance = self.world.clearance()
        reward = cfg.progress * (before - self._distance) + cfg.time
        reward += cfg.proximity * max(0.0, 1.0 - max(clearance, 0.0) / cfg.safe)
        if success:
            reward += cfg.goal
        if collision:
            reward += cfg.collision
        terminated = bool(success or collision)
        truncated = bool(self._steps >= self.max_steps and not terminated)
        return obs, float(reward), terminated, truncated, self._info(success, collision)

    def _target_distance(self) -> float:
        return math.hypot(self.target[0] - self.world.x, self.target[1] - self.world.y)

    def target_in_robot_frame(self) -> np.ndarray:
        """The target (2,) [m] in the robot frame (x forward, y left)."""
        dx, dy = self.target[0] - self.world.x, self.target[1] - self.world.y
        c, s = math.cos(self.world.yaw), math.sin(self.world.yaw)
        return np.array([c * dx + s * dy, -s * dx + c * dy])

    def _observe(self) -> np.ndarray:
        self._ranges = self.world.scan()
        return build_observation(self._ranges, None, self.target_in_robot_frame(),
                                 self.world.v, self.world.omega, self.obs_config,
                                 binner=self.binner)

    def _info(self, success: bool, collision: bool) -> dict:
        return {'is_success': bool(success), 'collision': bool(collision),
                'distance': self._distance, 'kind': self.kind,
                'walkers': self._walkers[0].tolist()}

    # ------------------------------------------------------------------ render
    def render(self):
        """An RGB image (H, W, 3) uint8 of the scene: walls, lidar hits, robot, target."""
        if self.render_mode != 'rgb_array' or self.grid is None:
            return None
        grid = self.grid
        blocked = grid.blocked(self.allow_unknown)[::-1]
        img = np.where(blocked[..., None], 40, 235).astype(np.uint8).repeat(3, axis=2)

        def paint(points, colour, radius=0.0):
            cells = grid.world_to_cell(points)
            r = max(0, int(round(radius / grid.resolution)))
            for dc in range(-r, r + 1):
                for dr in range(-r, r + 1):
                    if dc * dc + dr * dr > r * r:
                        continue
                    c = cells + [dc, dr]
                    ok = grid.in_bounds(c)
                    img[grid.height - 1 - c[ok, 1], c[ok, 0]] = colour

        if self._ranges is not None:
            r = self._ranges.astype(np.float64)
            hit = np.isfinite(r)
            a = self.lidar.angles[hit] + self.world.yaw
            paint(np.stack([self.world.x + r[hit] * np.cos(a),
                            self.world.y + r[hit] * np.sin(a)], 1), (30, 90, 230))
        if len(self._walkers[0]):
            paint(self.world.walker_poses[:, :2], (230, 150, 30), WALKER_RADIUS)
        paint(self.target[None], (30, 180, 60), self.goal_radius)
        paint(np.array([[self.world.x, self.world.y]]), (220, 40, 40), self.robot.radius)
        return img

    def close(self):
        """Release the world."""
        self.world.close()
