"""The robot model: differential-drive limits, the lidar's geometry, and the kinematics.

Frames: map frame x, y [m], yaw [rad] counter-clockwise from +x; robot frame x forward,
y left.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mdp_planner.core import robot

TWO_PI = 2.0 * math.pi


@dataclass(frozen=True)
class RobotConfig:
    """Differential-drive limits; defaults are a TurtleBot3 Burger (Nav2's tb3 params)."""

    radius: float = robot.BODY_RADIUS  # [m] body radius
    height: float = 0.192  # [m] body height
    max_linear: float = robot.MAX_LINEAR_SPEED  # [m/s]
    max_angular: float = robot.MAX_ANGULAR_SPEED  # [rad/s]
    max_linear_accel: float = robot.MAX_LINEAR_ACCEL  # [m/s^2]
    max_angular_accel: float = robot.MAX_ANGULAR_ACCEL  # [rad/s^2]

    def clamp(self, v: float, omega: float):
        """Clamp a command to the velocity limits; returns ``(v [m/s], omega [rad/s])``."""
        return (min(max(float(v), -self.max_linear), self.max_linear),
                min(max(float(omega), -self.max_angular), self.max_angular))


@dataclass(frozen=True)
class LidarConfig:
    """A planar lidar at the robot centre; defaults are an LDS-01 (TurtleBot3)."""

    beams: int = 360
    range_min: float = 0.12  # [m]
    range_max: float = 3.5  # [m]
    angle_min: float = 0.0  # [rad] first beam, from the robot heading, counter-clockwise
    fov: float = TWO_PI  # [rad] full circle: beams spaced fov / beams; else fov / (beams - 1)
    noise_std: float = 0.0  # [m] Gaussian range noise
    height: float = 0.17  # [m] scan plane above the floor

    @property
    def angle_increment(self) -> float:
        """Angle between neighbouring beams [rad]."""
        if self.beams <= 1:
            return 0.0
        full = self.fov >= TWO_PI - 1e-9
        return self.fov / (self.beams if full else self.beams - 1)

    @property
    def angles(self) -> np.ndarray:
        """Beam angles [rad] in the robot frame, shape (beams,)."""
        return self.angle_min + self.angle_increment * np.arange(self.beams)


def accelerate(v: float, omega: float, v_cmd: float, omega_cmd: float,
               robot: RobotConfig, dt: float):
    """Velocities [m/s, rad/s] after ``dt`` [s] of moving towards the command at the limits."""
    dv = robot.max_linear_accel * dt
    dw = robot.max_angular_accel * dt
    return (v + min(max(v_cmd - v, -dv), dv), omega + min(max(omega_cmd - omega, -dw), dw))


def integrate(x: float, y: float, yaw: float, v: float, omega: float, dt: float):
    """Pose after driving the exact arc of constant ``(v, omega)`` for ``dt`` [s]."""
    dth = omega * dt
    if abs(dth) < 1e-9:
        return x + v * dt * math.cos(yaw), y + v * dt * math.sin(yaw), yaw
    r = v / omega
    new = yaw + dth
    return (x + r * (math.sin(new) - math.sin(yaw)), y - r * (math.cos(new) - math.cos(yaw)),
            math.atan2(math.sin(new), math.cos(new)))
