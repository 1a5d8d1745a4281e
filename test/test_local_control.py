"""core.local_control: the control step controller_node and the stack replay share."""

import math

import numpy as np
import pytest

from mdp_planner.core.local_control import (RECOVERY_SPIN, ControlSettings, LocalController,
                                            ScanLayout, nearest_reading_angle, obstacle_within,
                                            policy_target, regulated_lookahead)
from mdp_planner.core.pure_pursuit import PathTracker

LAYOUT = ScanLayout.regular(360, 0.0, 2 * math.pi / 360, 0.12)  # 1 degree a beam
OPEN = np.full(360, np.inf)
S = ControlSettings()


def scan(**sectors):
    """OPEN with ``deg=(first, last, range)`` sectors set: ``scan(a=(355, 365, 0.25))``."""
    r = OPEN.copy()
    for first, last, value in sectors.values():
        r[np.arange(first, last) % 360] = value
    return r


def test_settings_from_parameters_ignore_other_names():
    s = ControlSettings.from_dict({'lookahead': 0.4, 'control_rate': 10.0, 'frame_id': 'map'})
    assert s.lookahead == 0.4 and s.goal_tolerance == S.goal_tolerance


def test_layout_angles_and_validity():
    assert LAYOUT.angles[90] == pytest.approx(math.pi / 2)
    assert LAYOUT.off_heading[270] == pytest.approx(math.pi / 2)
    assert LAYOUT.off_heading[180] == pytest.approx(math.pi)
    r = np.array([np.nan, np.inf, 0.05, 0.5] + [1.0] * 356)
    assert LAYOUT.valid(r)[:4].tolist() == [False, False, False, True]


def test_obstacle_within_the_travel_cone_and_the_body():
    ahead = scan(a=(355, 365, 0.19))
    assert obstacle_within(ahead, LAYOUT, S)
    assert not obstacle_within(ahead, LAYOUT, S, backward=True)
    assert obstacle_within(scan(a=(175, 185, 0.19)), LAYOUT, S, backward=True)
    assert not obstacle_within(scan(a=(40, 50, 0.19)), LAYOUT, S), 'outside the cone'
    assert obstacle_within(scan(a=(60, 65, 0.12)), LAYOUT, S), 'grazing the body side'
    assert not obstacle_within(scan(a=(100, 105, 0.12)), LAYOUT, S), 'rear half'
    assert not obstacle_within(scan(a=(355, 365, 0.21)), LAYOUT, S)
    off = ControlSettings(safety_distance=0.0)
    assert not obstacle_within(scan(a=(355, 365, 0.05 + 0.1)), LAYOUT, off)


def test_lookahead_shortens_near_an_obstacle_in_front():
    assert regulated_lookahead(OPEN, LAYOUT, S) == S.lookahead
    assert regulated_lookahead(scan(a=(30, 31, 0.3)), LAYOUT, S) == pytest.approx(0.45)
    assert regulated_lookahead(scan(a=(30, 31, 0.13)), LAYOUT, S) == S.recovery_lookahead
    assert regulated_lookahead(scan(a=(170, 190, 0.13)), LAYOUT, S) == S.lookahead


def test_nearest_reading_angle_is_signed():
    assert nearest_reading_angle(scan(a=(300, 301, 0.5)), LAYOUT) == pytest.approx(
        -math.radians(60))
    assert nearest_reading_angle(OPEN, LAYOUT) == 0.0


class Policy:
    """A stand-in TD3 actor that always answers ``action`` and counts its calls."""

    def __init__(self, action):
        self.action, self.calls = np.asarray(action, dtype=np.float32), 0
        self.obs = None

    def predict(self, obs, deterministic=True):
        assert obs.shape == (29,) and np.isfinite(obs).all()
        self.calls += 1
        self.obs = obs
        return self.action, None


def test_the_policy_target_comes_closer_near_a_jamb():
    path = [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]]
    pose = (0.0, 0.0, 0.0)
    assert np.allclose(policy_target(PathTracker(path), pose, OPEN, LAYOUT, S), [S.lookahead, 0])
    jamb = scan(a=(40, 42, 0.2))  # 0.2 m away, 40 degrees to the left: not in the safety cone
    assert np.allclose(policy_target(PathTracker(path), pose, jamb, LAYOUT, S), [0.3, 0.0])
    turned = (0.9, 0.0, math.pi / 2)  # at the corner, facing the next leg
    assert np.allclose(policy_target(PathTracker(path), turned, jamb, LAYOUT, S), [0.2, -0.1])
    policy = Policy([0.5, 0.0])
    ctl = LocalController(model=policy)
    ctl.set_path(path)
    assert ctl.step(pose, (0.0, 0.0), jamb, LAYOUT)[2] == 'td3'
    expected = ctl.observation(jamb, LAYOUT, [0.3, 0.0], (0.0, 0.0))
    assert np.array_equal(policy.obs, expected), 'the step steers to that target'


def test_pure_pursuit_drives_and_arrives():
    ctl = LocalController()
    assert ctl.step((0.0, 0.0, 0.0), (0.0, 0.0), OPEN, LAYOUT)[2] == 'stop'
    ctl.set_path([[0.0, 0.0], [2.0, 0.0]])
    v, omega, mode = ctl.step((0.0, 0.0, 0.0), (0.0, 0.0), OPEN, LAYOUT)
    assert mode == 'pursuit' and v == pytest.approx(S.max_linear_speed) and abs(omega) < 1e-9
    assert ctl.step((1.9, 0.0, 0.0), (0.2, 0.0), OPEN, LAYOUT)[2] == 'arrived'
    assert ctl.step((0.0, 0.0, 0.0), (0.0, 0.0), OPEN, LAYOUT) == (0.0, 0.0, 'arrived')
    ctl.set_path([[0.0, 0.0], [-2.0, 0.0]])
    assert not ctl.arrived and ctl.kind == 'pure_pursuit'


def test_safety_stop_backs_off_then_tracks_closely():
    policy = Policy([1.0, 0.0])
    ctl = LocalController(model=policy)
    ctl.set_path([[0.0, 0.0], [3.0, 0.05]])
    assert ctl.kind == 'td3'
    v, _, mode = ctl.step((0.0, 0.0, 0.0), (0.0, 0.0), OPEN, LAYOUT)
    assert mode == 'td3' and v == pytest.approx(S.max_linear_speed) and policy.calls == 1
    v, omega, mode = ctl.step((0.0, 0.0, 0.0), (0.0, 0.0), scan(a=(355, 365, 0.18)), LAYOUT)
    assert mode == 'safety' and v < 0.0 and omega > 0.0, 'backs off, turning to the path'
    assert ctl.careful_until == pytest.approx(ctl.tracker.progress + S.recovery_distance)
    v, _, mode = ctl.step((-0.05, 0.0, 0.0), (0.0, 0.0), OPEN, LAYOUT)
    assert mode == 'pursuit' and v > 0.0 and policy.calls == 2, 'short-lookahead pursuit'
    assert ctl.pursuit.lookahead == S.recovery_lookahead
    modes = [ctl.step((x, 0.0, 0.0), (0.2, 0.0), OPEN, LAYOUT)[2]
             for x in np.arange(0.1, 1.6, 0.1)]
    assert modes[:8] == ['pursuit'] * 8 and modes[-1] == 'td3', \
        'past recovery_distance the policy steers again'


def test_boxed_in_it_turns_away_from_the_nearest_reading():
    ctl = LocalController()
    ctl.set_path([[0.0, 0.0], [3.0, 0.0]])
    left_corner = scan(a=(80, 101, 0.122), b=(90, 91, 0.121))
    v, omega, mode = ctl.step((0.0, 0.0, 0.0), (0.0, 0.0), left_corner, LAYOUT)
    assert (v, omega, mode) == (0.0, -RECOVERY_SPIN, 'safety')
    right_corner = scan(a=(260, 281, 0.122), b=(270, 271, 0.121))
    assert ctl.step((0.0, 0.0, 0.0), (0.0, 0.0), right_corner, LAYOUT)[1] == RECOVERY_SPIN


def test_commands_are_clamped_and_non_finite_ones_pass_to_the_guard():
    ctl = LocalController(ControlSettings(max_linear_speed=0.1, max_angular_speed=1.0),
                          model=Policy([1.0, 1.0]))
    ctl.set_path([[0.0, 0.0], [3.0, 0.0]])
    v, omega, _ = ctl.step((0.0, 0.0, 0.0), (0.0, 0.0), OPEN, LAYOUT)
    assert (v, omega) == (0.1, 1.0)
    ctl.pursuit.command = lambda pose: (0.1, math.nan)
    ctl.set_policy(None)
    assert math.isnan(ctl.step((0.0, 0.0, 0.0), (0.0, 0.0), OPEN, LAYOUT)[1])


def test_new_settings_keep_the_path_and_progress():
    ctl = LocalController()
    ctl.set_path([[0.0, 0.0], [3.0, 0.0]])
    ctl.step((1.0, 0.0, 0.0), (0.2, 0.0), OPEN, LAYOUT)
    progress = ctl.tracker.progress
    ctl.configure(ControlSettings(lookahead=0.3))
    assert ctl.tracker.progress == progress and ctl.pursuit.tracker is ctl.tracker
    assert ctl.pursuit.lookahead == 0.3
