"""Walkers: back-and-forth motion on sim time, seen by the lidar, waiting for the robot."""

import math

import numpy as np
import pytest

from mdp_planner.sim.walkers import (MAX_WALKER_SPEED, WAIT_MARGIN, WALKER_RADIUS, Walkers,
                                     check_walkers)
from mdp_planner.sim.world import World
from test_world import room

ENGINES = ['bullet', 'planar']
ROBOT_RADIUS = 0.105  # [m] World's default robot
CONTACT = WALKER_RADIUS + ROBOT_RADIUS  # [m] centre distance at contact


def pacing(a, b, speed, t):
    """Where a walker from a to b and back at ``speed`` is at time ``t`` (never held)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    length = np.hypot(*(b - a))
    u = (speed * t) % (2 * length)
    return a + (b - a) * (u if u <= length else 2 * length - u) / length


@pytest.mark.parametrize('engine', ENGINES)
def test_walker_paces_back_and_forth_at_its_speed(engine):
    # Two walkers away from the robot: positions are the pacing formula at every sim time.
    walkers = [[0.0, 1.0, 3.0, 1.0, 0.5], [4.0, -1.5, 4.0, 1.5, 1.2]]
    world = World(room(), engine=engine, walkers=walkers)
    world.reset((0.5, -1.5, 0.0))
    assert world.walker_poses[:, :2] == pytest.approx(np.array([[0.0, 1.0], [4.0, -1.5]]))
    previous = world.walker_poses
    for k in range(1, 1401):  # 14 s: the first walker turns at 6 s and 12 s
        world.step()
        poses = world.walker_poses
        steps = np.hypot(*(poses[:, :2] - previous[:, :2]).T)
        assert steps == pytest.approx([0.5 * 0.01, 1.2 * 0.01], abs=1e-9)
        previous = poses
        if k % 50 == 0:
            for (x0, y0, x1, y1, v), pose in zip(walkers, poses):
                assert pose[:2] == pytest.approx(pacing((x0, y0), (x1, y1), v, world.time),
                                                 abs=1e-9)
    assert world.time == pytest.approx(14.0)
    # At 14 s: the first is 1 m out from its start again (7 m walked), heading +x; the
    # second has walked 16.8 m = 2 periods of 6 m plus 4.8 m: 1.8 m back from the far end.
    assert world.walker_poses == pytest.approx(np.array([[1.0, 1.0, 0.0],
                                                         [4.0, -0.3, -math.pi / 2]]))
    assert not world.walkers_waiting.any() and world.collisions == 0
    # reset: back at their first points, with the robot.
    world.reset((0.5, -1.5, 0.0))
    assert world.walker_poses[:, :2] == pytest.approx(np.array([[0.0, 1.0], [4.0, -1.5]]))
    world.close()


def test_walker_list_checks():
    assert check_walkers([]) is None
    assert check_walkers([0, 0, 1, 1, 2.0]) is None
    for bad in ([0, 0, 1, 1], [0, 0, 1, 1, 0.0], [0, 0, 1, 1, -0.5],
                [0, 0, 1, 1, MAX_WALKER_SPEED + 0.1], [0, math.nan, 1, 1, 1.0],
                [0, 0, math.inf, 1, 1.0], [0, 0, 1, 1, True]):
        assert check_walkers(bad), bad
    world = World(room(), engine='planar', walkers=[0, 0, 1, 0, 1.0])
    with pytest.raises(ValueError):
        world.set_walkers([0, 0, 1, 0, 9.0])
    assert world.walkers.tolist() == [[0, 0, 1, 0, 1.0]]  # unchanged
    world.set_walkers([])
    assert len(world.walker_poses) == 0 and len(world.walkers) == 0
    # A walker given on a point stands there.
    still = Walkers([2.0, 1.0, 2.0, 1.0, 1.0])
    assert still.step(0.5, 0.0, 0.0, ROBOT_RADIUS) == 0.0
    assert still.xy.tolist() == [[2.0, 1.0]]


def ray_hits_circle(world, centre):
    """Exact ranges [m] of the world's beams to a walker circle at ``centre`` (inf: miss)."""
    x, y, yaw = world.pose
    a = yaw + world.scan_angles
    cx, cy = centre[0] - x, centre[1] - y
    b = np.cos(a) * cx + np.sin(a) * cy
    disc = WALKER_RADIUS ** 2 - (cx * cx + cy * cy) + b * b
    return np.where((disc >= 0) & (b > 0), b - np.sqrt(np.maximum(disc, 0)), np.inf), b, disc


def test_lidar_sees_walkers_planar_exact_and_bullet_agrees():
    # A walker crossing 1.5 m ahead of a robot in an open room (walls 2 m and more away,
    # except behind): each engine's scans against the exact circle, at several times.
    walkers = [[1.5, -1.5, 1.5, 1.5, 0.75]]
    worlds = {e: World(room(), engine=e, walkers=walkers) for e in ENGINES}
    for w in worlds.values():
        w.reset((0.0, 0.0, 0.0))
    seen = 0
    for _ in range(12):
        scans = {e: w.scan().astype(np.float64) for e, w in worlds.items()}
        centre = worlds['planar'].walker_poses[0, :2]
        assert worlds['bullet'].walker_poses[0, :2] == pytest.approx(centre)
        exact, foot, disc = ray_hits_circle(worlds['planar'], centre)
        on = np.isfinite(exact)
        seen += int(on.sum())
        # Planar: exact on the walker (float32 ranges).
        assert scans['planar'][on] == pytest.approx(exact[on], abs=1e-6)
        # Bullet: the same rays hit, but grazing ones (its ray cast finds the cylinder to
        # about 1 mm); through the walker's middle within 1.5 mm of exact; walls alike.
        perp = np.sqrt(np.maximum(WALKER_RADIUS ** 2 - disc, 0.0))  # ray-to-centre distance
        clear = np.abs(perp - WALKER_RADIUS) > 2e-3
        assert np.array_equal(np.isfinite(scans['bullet'][clear]),
                              np.isfinite(scans['planar'][clear]))
        middle = on & (perp < 0.15)
        assert scans['bullet'][middle] == pytest.approx(exact[middle], abs=1.5e-3)
        walls = clear & ~on & np.isfinite(scans['planar'])
        assert scans['bullet'][walls] == pytest.approx(scans['planar'][walls], abs=1e-4)
        for w in worlds.values():
            w.step(0.25)
    assert seen > 100  # it crossed the beams ahead of the robot for most of the run
    # The ray straight ahead when the walker is right in front: 1.5 - 0.25 m on both.
    for w in worlds.values():
        w.reset((0.0, 0.0, 0.0))
        w.step(2.0)
        assert w.walker_poses[0, :2] == pytest.approx([1.5, 0.0])
        assert w.scan()[0] == pytest.approx(1.25, abs=1e-3)
        w.close()


@pytest.mark.parametrize('engine', ENGINES)
def test_signed_distance_to_walkers(engine):
    world = World(room(), engine=engine, walkers=[[2.0, 0.0, 2.0, 0.0, 1.0]])
    for d in (0.2, 0.05, 1e-4, 0.0, -0.01):
        world.reset((2.0 - CONTACT - d, 0.0, 0.0))
        expected = d if engine == 'planar' else min(d, 0.05)  # bullet queries 5 cm
        assert world.clearance() == pytest.approx(expected, abs=2e-6)
    world.close()


@pytest.mark.parametrize('engine', ENGINES)
def test_walker_waits_for_a_robot_in_its_way(engine):
    # The robot stands on the walker's segment: the walker stops short of it (never
    # touching), and walks on as soon as the robot has moved out of the way.
    world = World(room(), engine=engine, walkers=[[0.0, 1.0, 3.0, 1.0, 1.0]])
    world.reset((2.0, 1.0, math.pi / 2))
    gaps = []
    for _ in range(300):
        world.step()
        gaps.append(world.clearance())
    x = world.walker_poses[0, 0]
    assert world.walkers_waiting.all()
    assert 2.0 - CONTACT - WAIT_MARGIN - 0.011 <= x < 2.0 - CONTACT - WAIT_MARGIN
    assert min(gaps) > WAIT_MARGIN - 0.011 and world.collisions == 0
    # The robot drives off sideways (+y): the walker resumes once it is clear.
    world.set_command(0.22, 0.0)
    world.step(2.5)
    assert not world.walkers_waiting.any()
    assert world.walker_poses[0, 0] > x + 0.5
    assert world.collisions == 0
    # Walking away from a robot right behind it is not waiting.
    world.reset((0.0 - CONTACT - 0.01, 1.0, 0.0))
    world.step()
    assert not world.walkers_waiting.any()
    world.close()


@pytest.mark.parametrize('engine', ENGINES)
def test_robot_driving_into_a_walker_counts_each_contact_once(engine):
    # A walker comes head-on and waits short of the robot; the robot drives into it
    # (one contact however long it pushes), backs off (the walker follows up to its
    # margin) and drives into it again: two contacts, never inside the walker.
    world = World(room(), engine=engine, walkers=[[2.0, 0.0, -1.0, 0.0, 0.5]])
    world.reset((0.0, 0.0, 0.0))
    worst = math.inf
    for v, duration, contacts in ((0.0, 4.0, 0), (0.22, 3.0, 1), (-0.22, 1.0, 1),
                                  (0.0, 1.0, 1), (0.22, 2.0, 2)):
        world.set_command(v, 0.0)
        for _ in range(int(round(duration / world.physics_dt))):
            world.step()
            worst = min(worst, world.clearance())
        assert world.collisions == contacts
        assert world.walkers_waiting.all()
    assert worst >= -1e-6
    assert world.walker_poses[0, 0] - world.x == pytest.approx(CONTACT, abs=1e-5)
    # A walker crossing the robot's line: the robot runs into its side.
    world.set_walkers([[1.0, -0.8, 1.0, 1.5, 0.3]])
    world.reset((0.0, 0.0, 0.0))
    world.set_command(0.22, 0.0)
    worst = math.inf
    for _ in range(600):
        world.step()
        worst = min(worst, world.clearance())
    assert worst >= -1e-6 and world.collisions >= 1
    world.close()


def test_walkers_are_deterministic_and_match_across_engines():
    # Same commands, same walkers: identical runs, and both engines drive alike.
    walkers = [[1.0, -1.5, 1.0, 1.5, 0.5], [3.0, 1.0, 0.0, -1.0, 0.7]]
    rng = np.random.default_rng(3)
    cmds = np.column_stack([rng.uniform(0.0, 0.22, 150), rng.uniform(-1.0, 1.0, 150)])
    runs = []
    for engine in ('planar', 'planar', 'bullet'):
        world = World(room(), engine=engine, walkers=walkers)
        world.reset((0.0, 0.0, 0.0))
        trace = []
        for v, w in cmds:
            world.set_command(v, w)
            world.step(0.05)
            trace.append(list(world.pose) + world.walker_poses[:, :2].ravel().tolist())
        runs.append((np.array(trace), world.collisions))
        world.close()
    assert np.array_equal(runs[0][0], runs[1][0]) and runs[0][1] == runs[1][1]
    assert runs[2][0] == pytest.approx(runs[0][0], abs=1e-4) and runs[2][1] == runs[0][1]


def test_world_keeps_a_walkers_progress():
    world = World(room(), engine='planar', walkers=[[0.0, 1.0, 2.0, 1.0, 1.0]])
    world.step(3.0)
    assert world.walker_travelled == pytest.approx([3.0])
    copy = World(room(), engine='planar')
    copy.set_walkers(world.walkers, travelled=world.walker_travelled)
    assert copy.walker_poses == pytest.approx(world.walker_poses)
    assert copy.walker_poses[0] == pytest.approx([1.0, 1.0, math.pi])


def test_stack_option_record_and_render(tmp_path):
    # `stack --walker X0 Y0 X1 Y1 SPEED` (repeatable) reaches sim_node's parameter and the
    # record; the record keeps each walker's sampled poses; render draws them.
    from conftest import DEFAULT_MAP
    from mdp_planner.bringup import node_overrides, parse_args
    from mdp_planner.tools.record import RunRecord
    from mdp_planner.tools.render import WALKER_COLOUR, render

    args = parse_args(['--walker', '0', '-1.6', '0', '1.6', '0.3',
                       '--walker', '-1', '1', '1', '1', '1.5'])
    sim = node_overrides(args, str(DEFAULT_MAP))['sim_node']
    assert sim['walkers'] == [0.0, -1.6, 0.0, 1.6, 0.3, -1.0, 1.0, 1.0, 1.0, 1.5]
    assert 'walkers' not in node_overrides(parse_args([]), str(DEFAULT_MAP))['sim_node']
    for bad in (['0', '0', '1', '1', '0'], ['0', '0', '1', '1', '3'], ['0', '0', '1', 'nan', '1']):
        with pytest.raises(SystemExit):
            parse_args(['--walker', *bad])

    record = RunRecord(map=str(DEFAULT_MAP), start=[-2.0, -0.5, 0.0], goal=[1.9, 0.5, 0.0])
    record.set_walkers(args.walker)
    for k in range(30):
        t = 0.05 * k  # poses come with each scan; kept every 0.1 s
        record.add_walker_poses(t, [[0.0, -1.6 + 0.3 * t, 1.57], [-1.0 + 1.5 * t, 1.0, 0.0]])
    assert [w['segment'] for w in record.walkers] == [[0, -1.6, 0, 1.6], [-1, 1, 1, 1]]
    assert [w['speed'] for w in record.walkers] == [0.3, 1.5]
    traj = np.array(record.walkers[1]['trajectory'])
    assert len(traj) == 15 and traj[-1] == pytest.approx([1.4, 1.1, 1.0])
    record.save(str(tmp_path / 'run.json'))
    loaded = RunRecord.load(str(tmp_path / 'run.json'))
    assert loaded.walkers == record.walkers and loaded.walker_radius == WALKER_RADIUS
    render(loaded, str(tmp_path / 'run.png'))
    assert (tmp_path / 'run.png').stat().st_size > 10_000
    import matplotlib.colors
    assert matplotlib.colors.to_hex(WALKER_COLOUR) == WALKER_COLOUR
