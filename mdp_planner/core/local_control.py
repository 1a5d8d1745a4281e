"""The local controller's control step: TD3 or pure pursuit, the safety stop, the recovery.

One definition for controller_node (which adds the message checks and timeouts) and the
ROS-free replay of stack drives (``benchmarks/td3_replay.py``). Poses are in the frame of
the path (the map frame in the stack), scans in the robot frame (x forward, y left).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import numpy as np

from mdp_planner.core import robot
from mdp_planner.core.observation import ObservationConfig, action_to_command, build_observation
from mdp_planner.core.pure_pursuit import PathTracker, PurePursuit, to_robot_frame
from mdp_planner.core.settings import known_fields

TRAVEL_CONE = math.radians(35.0)  # [rad] half-angle of the "direction of travel" for safety
BODY_MARGIN = 0.02           # [m] beyond the footprint: a reading this close is a contact
LOOKAHEAD_PER_CLEARANCE = 1.5  # pure pursuit looks ahead at most this times the clearance
RECOVERY_SPEED = 0.25        # backing-off speed as a fraction of max_linear_speed
RECOVERY_TURN_GAIN = 1.5     # [1/s] turn rate per radian of bearing to the path, backing off
RECOVERY_SPIN = 0.5          # [rad/s] boxed in ahead and behind: turn in place at this rate


@dataclass(frozen=True)
class ControlSettings:
    """What the control step is tuned by; controller_node's parameters of the same names."""

    lookahead: float = 0.6                  # [m] point ahead on the path steered to
    goal_tolerance: float = 0.15            # [m] arrived this close to the path's end
    max_linear_speed: float = robot.MAX_LINEAR_SPEED      # [m/s]
    max_angular_speed: float = robot.MAX_ANGULAR_SPEED    # [rad/s]
    max_angular_accel: float = robot.MAX_ANGULAR_ACCEL    # [rad/s^2] spot turns slow in time
    safety_distance: float = 0.2            # [m] a reading this close ahead: no forward motion
    footprint_radius: float = robot.BODY_RADIUS           # [m] the robot body
    rotate_to_heading_angle: float = 0.4    # [rad] pure pursuit turns on the spot above this
    recovery_lookahead: float = 0.25        # [m] pure pursuit's lookahead after a safety stop
    recovery_distance: float = 1.0          # [m] path length tracked that way

    @classmethod
    def from_dict(cls, values: dict) -> 'ControlSettings':
        """Settings from a parameter dict; names that are not settings are ignored."""
        return cls(**{k: float(v) for k, v in known_fields(cls, values).items()})


class ScanLayout:
    """The beam geometry of a lidar: angles [rad, robot frame] and ``range_min`` [m].

    Built once per layout (it caches the angles off the heading and the TD3 sector binner).
    """

    def __init__(self, angles, range_min: float):
        self.angles = np.asarray(angles, dtype=np.float64)
        self.range_min = float(range_min)
        self.off_heading = np.abs(np.angle(np.exp(1j * self.angles)))  # [rad], 0..pi
        self._binners = {}

    @classmethod
    def regular(cls, n: int, angle_min: float, angle_increment: float, range_min: float):
        """``n`` beams from ``angle_min`` [rad], ``angle_increment`` [rad] apart."""
        return cls(angle_min + angle_increment * np.arange(n), range_min)

    def valid(self, ranges: np.ndarray) -> np.ndarray:
        """Mask of the readings that are finite and at least ``range_min``."""
        return np.isfinite(ranges) & (ranges >= self.range_min)

    def binner(self, config: ObservationConfig):
        """The observation's sector binner for this layout (cached per config)."""
        if config not in self._binners:
            self._binners[config] = config.binner(self.angles, self.range_min)
        return self._binners[config]


def obstacle_within(ranges: np.ndarray, layout: ScanLayout, settings: ControlSettings,
                    backward: bool = False) -> bool:
    """Motion forward (or ``backward``) would soon touch something the scan sees.

    True for a reading closer than ``safety_distance`` within TRAVEL_CONE of that
    direction, or one within ``footprint_radius`` + BODY_MARGIN anywhere in that half of
    the robot: a wall grazing the side of the body, which the cone misses, stops a forward
    step (and, in the simulator as on a real robot, the turn with it).
    """
    d = settings.safety_distance
    if d <= 0.0:
        return False
    valid = layout.valid(ranges)
    r, off = ranges[valid], layout.off_heading[valid]
    rel = math.pi - off if backward else off  # angle off the direction of travel
    body = settings.footprint_radius + BODY_MARGIN
    return bool(np.any(((rel <= TRAVEL_CONE) & (r < d)) | ((rel < 0.5 * math.pi) & (r < body))))


def regulated_lookahead(ranges: np.ndarray, layout: ScanLayout,
                        settings: ControlSettings) -> float:
    """The lookahead [m] of pure pursuit and of the TD3 target, shortened near obstacles ahead.

    Pure pursuit cuts a corner by a fraction of its lookahead; where the nearest reading
    in the front half is close (a door jamb), a lookahead of LOOKAHEAD_PER_CLEARANCE times
    that distance (at least ``recovery_lookahead``) keeps the robot on the path, which the
    planner laid with the robot's margin.
    """
    valid = layout.valid(ranges)
    front = layout.off_heading[valid] < 0.5 * math.pi
    if not front.any():
        return settings.lookahead
    near = float(ranges[valid][front].min())
    return min(settings.lookahead,
               max(settings.recovery_lookahead, LOOKAHEAD_PER_CLEARANCE * near))


def policy_target(tracker: PathTracker, pose, ranges: np.ndarray, layout: ScanLayout,
                  settings: ControlSettings) -> np.ndarray:
    """The TD3 actor's target (2,) [m, robot frame]: the path point a regulated lookahead on.

    The point :func:`regulated_lookahead` ahead of ``tracker``'s progress: near a door
    jamb it comes closer, so the policy turns where the path turns instead of cutting the
    corner towards the jamb (with a fixed lookahead, the replay of the stack's drives grazed
    jambs at 0.2 s of command latency). ``pose`` (x [m], y [m], yaw [rad]) is in the path's
    frame. The training environment places its target by this rule too.
    """
    target = tracker.lookahead_point(pose[:2], regulated_lookahead(ranges, layout, settings))
    return to_robot_frame(target, pose)


def nearest_reading_angle(ranges: np.ndarray, layout: ScanLayout) -> float:
    """Signed angle [rad] (robot frame, left positive) of the closest valid reading; 0 if none."""
    valid = layout.valid(ranges)
    if not valid.any():
        return 0.0
    return float(np.angle(np.exp(1j * layout.angles[valid][np.argmin(ranges[valid])])))


class LocalController:
    """Follow a path with the TD3 actor (``model``) or pure pursuit, with the safety stop.

    ``step`` is one control step. A reading within ``safety_distance`` of the direction of
    travel turns forward motion into a slow back-off toward the path (or, boxed in ahead
    and behind, a turn in place), after which pure pursuit on the short
    ``recovery_lookahead`` tracks the next ``recovery_distance`` of the path.
    """

    def __init__(self, settings: ControlSettings = ControlSettings(), model=None,
                 obs_config: Optional[ObservationConfig] = None):
        self.model = model  # anything with predict(obs, deterministic) -> (action, _)
        self.obs_config = obs_config or ObservationConfig()
        self.tracker: Optional[PathTracker] = None
        self.arrived = False
        self.careful_until = 0.0  # path arc length [m] up to which recovery tracking holds
        self.configure(settings)

    @property
    def kind(self) -> str:
        """``'td3'`` with a model, else ``'pure_pursuit'``."""
        return 'td3' if self.model is not None else 'pure_pursuit'

    def configure(self, settings: ControlSettings):
        """New settings; the path and the progress along it stay."""
        self.settings = s = settings
        self.pursuit = PurePursuit(s.lookahead, s.max_linear_speed, s.max_angular_speed,
                                   s.goal_tolerance, rotate_angle=s.rotate_to_heading_angle,
                                   max_angular_accel=s.max_angular_accel)
        if self.tracker is not None:
            self.pursuit.tracker = self.tracker

    def set_policy(self, model, obs_config: Optional[ObservationConfig] = None):
        """Steer with ``model`` (None: pure pursuit), observing by ``obs_config``."""
        self.model = model
        self.obs_config = obs_config or ObservationConfig()

    def set_path(self, points):
        """Follow ``points`` ((n, 2) [m]); an empty path clears it (every step then stops)."""
        points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        self.arrived = False
        self.careful_until = 0.0
        self.pursuit.set_path(points)
        self.tracker = PathTracker(points) if len(points) else None
        self.pursuit.tracker = self.tracker

    def observation(self, ranges, layout: ScanLayout, target_xy, vel) -> np.ndarray:
        """The TD3 observation: scan, ``target_xy`` [m, robot frame], ``vel`` (v, omega)."""
        return build_observation(ranges, layout.angles, target_xy, vel[0], vel[1],
                                 self.obs_config, binner=layout.binner(self.obs_config))

    def policy_command(self, ranges, layout: ScanLayout, target_xy, vel):
        """The TD3 actor's ``(v [m/s], omega [rad/s])`` for ``target_xy`` [m, robot frame]."""
        action, _ = self.model.predict(self.observation(ranges, layout, target_xy, vel),
                                       deterministic=True)
        c = self.obs_config
        return action_to_command(action, c.max_linear, c.max_angular)

    def step(self, pose, vel, ranges, layout: ScanLayout):
        """One control step: ``(v [m/s], omega [rad/s], mode)``, within the speed limits.

        ``pose`` (x [m], y [m], yaw [rad]) in the path's frame, ``vel`` the measured
        (v [m/s], omega [rad/s]), ``ranges`` [m] the scan's readings in ``layout``. The
        mode is ``'stop'`` (no path), ``'arrived'``, ``'td3'``, ``'pursuit'`` or
        ``'safety'`` (the forward step was stopped: backing off or turning in place).
        """
        s = self.settings
        if self.tracker is None or self.arrived:
            return 0.0, 0.0, 'arrived' if self.arrived else 'stop'
        goal = self.tracker.goal
        if math.hypot(goal[0] - pose[0], goal[1] - pose[1]) <= s.goal_tolerance:
            self.arrived = True
            return 0.0, 0.0, 'arrived'
        ranges = np.asarray(ranges, dtype=np.float64)
        careful = self.tracker.progress < self.careful_until
        if self.model is not None and not careful:
            v, omega = self.policy_command(ranges, layout,
                                           policy_target(self.tracker, pose, ranges, layout, s),
                                           vel)
            mode = 'td3'
        else:
            self.pursuit.lookahead = (s.recovery_lookahead if careful
                                      else regulated_lookahead(ranges, layout, s))
            v, omega = self.pursuit.command(pose)
            mode = 'pursuit'
        if v > 0.0 and obstacle_within(ranges, layout, s):
            v, omega = self._recovery_command(pose, ranges, layout)
            mode = 'safety'
        return (_clamp(v, s.max_linear_speed), _clamp(omega, s.max_angular_speed), mode)

    def _recovery_command(self, pose, ranges, layout: ScanLayout):
        """Back off (if the rear is clear) while turning toward the path close ahead.

        Boxed in ahead and behind (a corner grazing the body's side reads in both halves),
        it turns in place instead, carrying the nearest reading toward the rear: a round
        body can always turn, and turning toward the path may not move it at all.
        """
        s = self.settings
        self.careful_until = self.tracker.progress + s.recovery_distance
        if obstacle_within(ranges, layout, s, backward=True):
            return 0.0, -math.copysign(RECOVERY_SPIN, nearest_reading_angle(ranges, layout))
        target = to_robot_frame(self.tracker.lookahead_point(pose[:2], s.recovery_lookahead),
                                pose)
        bearing = math.atan2(target[1], target[0])
        return -RECOVERY_SPEED * s.max_linear_speed, RECOVERY_TURN_GAIN * bearing


def _clamp(x: float, limit: float) -> float:
    """``x`` within ``[-limit, limit]``; NaN and inf stay (the caller's last guard stops)."""
    x = float(x)
    return min(max(x, -limit), limit) if math.isfinite(x) else x
