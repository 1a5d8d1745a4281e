"""The simulated world: kinematics, limits, lidar geometry, contacts, blockers, determinism."""

import math

import numpy as np
import pytest
from scipy import ndimage

from conftest import DEFAULT_MAP, MAPS
from mdp_planner.core.occupancy import OccupancyGrid
from mdp_planner.sim.world import (LidarConfig, PlanarEngine, RobotConfig, World, grid_boxes,
                                   merge_rectangles)

ENGINES = ['bullet', 'planar']
RES = 0.05


def room(width=6.0, height=4.0, wall_x=None):
    """A free room (origin (-1, -2)) with an optional 0.2 m thick wall whose face is at x."""
    w, h = int(round(width / RES)), int(round(height / RES))
    data = np.zeros((h, w), dtype=np.int8)
    if wall_x is not None:
        c = int(round((wall_x + 1.0) / RES))
        data[:, c:c + 4] = 100
    return OccupancyGrid(data, RES, (-1.0, -2.0, 0.0))


def drive(world, v, omega, duration):
    world.set_command(v, omega)
    world.step(duration)
    world.set_command(0.0, 0.0)
    world.step(1.0)  # come to rest within the deceleration limits


@pytest.mark.parametrize('engine', ENGINES)
def test_straight_and_turn(engine):
    world = World(room(), engine=engine)
    world.reset((0.0, 0.0, 0.0))
    drive(world, 0.2, 0.0, 5.0)
    assert world.x == pytest.approx(1.0, rel=0.01)
    assert abs(world.y) < 1e-9 and world.collisions == 0
    world.reset((0.0, 0.0, 0.0))
    drive(world, 0.0, 1.0, math.pi)
    assert abs(abs(math.degrees(world.yaw)) - 180.0) < 1.0
    assert math.hypot(world.x, world.y) < 1e-9
    world.close()


def test_limits_clamp_and_acceleration():
    robot = RobotConfig()
    world = World(room(), robot=robot, engine='planar', physics_dt=0.01)
    world.reset((0.0, 0.0, 0.0))
    assert world.set_command(1.0, 10.0) == (robot.max_linear, robot.max_angular)
    assert world.set_command(-1.0, -10.0) == (-robot.max_linear, -robot.max_angular)
    world.set_command(1.0, 10.0)
    world.step()
    assert world.v == pytest.approx(robot.max_linear_accel * 0.01)
    assert world.omega == pytest.approx(robot.max_angular_accel * 0.01)
    world.step(1.5)
    assert world.velocity == (robot.max_linear, robot.max_angular)
    with pytest.raises(ValueError):
        world.set_command(float('nan'), 0.0)
    assert world.v_cmd == robot.max_linear  # a bad command leaves the last one in place


@pytest.mark.parametrize('engine', ENGINES)
def test_lidar_range_to_wall_and_out_of_range(engine):
    world = World(room(wall_x=2.0), engine=engine)
    world.reset((0.5, 0.0, 0.0))
    ranges = world.scan()
    lidar = world.lidar
    assert ranges.shape == (lidar.beams,) and ranges.dtype == np.float32
    assert abs(ranges[0] - 1.5) <= RES  # beam 0 looks along the heading
    # 45 degrees: the wall at 1.5 / cos(45) = 2.12 m; the beam behind sees the room's
    # far wall 1.5 m away; beams to the side reach the side walls 2 m away.
    assert abs(ranges[45] - 1.5 * math.sqrt(2.0)) <= RES
    assert abs(ranges[180] - 1.5) <= RES
    assert abs(ranges[90] - 2.0) <= RES
    # From farther away the wall is beyond range_max: +inf (REP 117).
    world.set_map(room(width=12.0, height=12.0))
    world.reset((3.0, 4.0, 0.0))
    assert np.isinf(world.scan()[0])
    world.close()


@pytest.mark.parametrize('engine', ENGINES)
def test_full_speed_into_wall_stops_at_it(engine):
    world = World(room(wall_x=2.0), engine=engine)
    world.reset((0.5, 0.0, 0.0))
    world.set_command(0.22, 0.0)
    xs = []
    for _ in range(1000):  # 10 s: the wall is reached after about 6.3 s
        world.step()
        xs.append(world.x)
        assert world.clearance() >= -1e-6  # never inside
    face = 2.0 - world.robot.radius
    assert face - 2e-3 <= world.x <= face + 1e-6
    assert world.collisions == 1 and world.blocked
    assert np.all(np.diff(xs) >= -1e-12)
    # Back off, come again: a second contact.
    drive(world, -0.2, 0.0, 1.0)
    assert not world.blocked and world.x < face - 0.1
    world.set_command(0.22, 0.0)
    world.step(3.0)
    assert world.collisions == 2
    world.close()


def test_blockers_appear_move_and_go():
    world = World(room(), engine='planar')
    world.reset((0.0, 0.0, 0.0))
    free = world.scan()[0]
    bid = world.add_blocker(1.0, 0.0, size=(0.2, 0.2))
    assert world.scan()[0] == pytest.approx(0.9, abs=1e-5)
    world.move_blocker(bid, 0.5, 0.0)
    assert world.scan()[0] == pytest.approx(0.4, abs=1e-5)
    world.remove_blocker(bid)
    assert world.scan()[0] == free
    ids = world.set_blockers([(1.0, 0.0), (0.0, 1.0, 0.3)], size=(0.2, 0.2))
    assert len(ids) == 2 and len(world.blockers) == 2
    assert 0.8 < world.scan()[90] < 0.95


def test_blocker_dropped_on_robot_lets_it_escape():
    world = World(room(), engine='planar')
    world.reset((0.0, 0.0, 0.0))
    world.add_blocker(0.1, 0.0, size=(0.2, 0.2))
    assert world.clearance() < 0.0
    drive(world, -0.2, 0.0, 2.0)  # backing out does not deepen the overlap
    assert world.x < -0.2 and world.clearance() > 0.0


def test_determinism_with_noise():
    lidar = LidarConfig(noise_std=0.01)
    runs = []
    for seed in (7, 7, 8):
        world = World(room(wall_x=2.0), lidar=lidar, engine='planar', seed=seed)
        world.reset((0.0, 0.5, 0.3))
        poses, scans = [], []
        for k in range(300):
            world.set_command(0.22 * math.sin(k / 20.0), 1.5 * math.cos(k / 15.0))
            world.step(0.02)
            poses.append(world.pose)
            scans.append(world.scan())
        runs.append((np.array(poses), np.array(scans)))
    assert np.array_equal(runs[0][0], runs[1][0]) and np.array_equal(runs[0][1], runs[1][1])
    assert np.array_equal(runs[0][0], runs[2][0])  # noise never moves the robot
    assert not np.array_equal(runs[0][1], runs[2][1])  # another seed, other noise


def test_engines_agree_on_a_real_map():
    grid = OccupancyGrid.from_yaml(str(DEFAULT_MAP))
    bullet, planar = World(grid, engine='bullet'), World(grid, engine='planar')
    rng = np.random.default_rng(0)
    cells = np.argwhere(grid.clearance() > 0.2)
    diffs = []
    for r, c in cells[rng.integers(len(cells), size=15)]:
        pose = (*grid.cell_to_world([[c, r]])[0], rng.uniform(-math.pi, math.pi))
        bullet.reset(pose)
        planar.reset(pose)
        a, b = bullet.scan().astype(float), planar.scan().astype(float)
        both = np.isfinite(a) & np.isfinite(b)
        diffs.append(np.abs(a[both] - b[both]))
        assert np.mean(np.isfinite(a) == np.isfinite(b)) > 0.99
        assert bullet.clearance() == pytest.approx(min(planar.clearance(), 0.05), abs=1e-4)
    diffs = np.concatenate(diffs)
    # pybullet's ray test is approximate to a few mm; the planar engine is exact.
    assert np.quantile(diffs, 0.99) < 0.01 and np.median(diffs) < 2e-3
    bullet.close()


def dense_cast(boxes, x, y, angles, range_max):
    """Reference: every ray against every box (slab test), box frames."""
    out = np.full(len(angles), np.inf)
    for cx, cy, sx, sy, yaw in boxes:
        c, s = math.cos(yaw), math.sin(yaw)
        ox, oy = c * (x - cx) + s * (y - cy), -s * (x - cx) + c * (y - cy)
        dx, dy = np.cos(angles - yaw), np.sin(angles - yaw)
        with np.errstate(all='ignore'):
            t1x, t2x = (-sx / 2 - ox) / dx, (sx / 2 - ox) / dx
            t1y, t2y = (-sy / 2 - oy) / dy, (sy / 2 - oy) / dy
        tmin = np.fmax(np.fmin(t1x, t2x), np.fmin(t1y, t2y))
        tmax = np.fmin(np.fmax(t1x, t2x), np.fmax(t1y, t2y))
        out = np.minimum(out, np.where((tmax >= tmin) & (tmax >= 0), np.maximum(tmin, 0), np.inf))
    out[out > range_max] = np.inf
    return out


def test_planar_cast_is_exact():
    rng = np.random.default_rng(3)
    for trial in range(60):
        n_boxes = int(rng.integers(1, 25))
        boxes = np.column_stack([rng.uniform(-4, 4, (n_boxes, 2)),
                                 rng.uniform(0.05, 3, (n_boxes, 2)),
                                 rng.uniform(-3, 3, n_boxes) * (trial % 2)])
        engine = PlanarEngine(0.105, 3.5)
        engine.set_static(boxes[:n_boxes // 2])
        engine.set_blockers(boxes[n_boxes // 2:])
        x, y = rng.uniform(-4, 4, 2)
        n = int(rng.choice([360, 24, 7]))
        a0, inc = rng.uniform(-7, 7), 2 * math.pi / n
        got = engine.cast(x, y, a0, inc, n)
        ref = dense_cast(boxes, x, y, a0 + inc * np.arange(n), 3.5)
        assert np.array_equal(np.isinf(got), np.isinf(ref))
        finite = np.isfinite(ref)
        assert np.allclose(got[finite], ref[finite], atol=1e-9)


def test_sealed_pockets_are_filled():
    data = np.zeros((40, 40), dtype=np.int8)
    data[5:9, 5:9] = 100
    data[6:8, 6:8] = 0  # a 0.1 m pocket inside a pillar: too small for the robot
    data[20:35, 20:35] = 100
    data[21:34, 21:34] = 0  # a walled-in 0.65 m room: the robot fits, it stays free
    grid = OccupancyGrid(data, RES, (0.0, 0.0, 0.0))
    world = World(grid, engine='planar')
    engine = world._engine
    assert engine.signed_distance(0.35, 0.35) < -engine.radius  # pocket centre: solid
    world.reset((1.375, 1.375, 0.0))
    assert world.clearance() > 0.1  # room centre: free
    plain = grid_boxes(grid)
    assert len(world.static_boxes) < len(plain)


def rasterise(rects, shape):
    covered = np.zeros(shape, dtype=bool)
    for r, c, h, w in rects:
        covered[r:r + h, c:c + w] = True
    return covered


def test_merge_rectangles_covers_exactly():
    rng = np.random.default_rng(1)
    allowed = rng.random((60, 80)) < 0.6
    required = allowed & (rng.random((60, 80)) < 0.7)
    rects = merge_rectangles(allowed, required)
    covered = rasterise(rects, allowed.shape)
    assert np.all(covered[required]) and not np.any(covered & ~allowed)


@pytest.mark.parametrize('name', ['tb3_sandbox', 'warehouse'])
def test_real_map_boxes(name):
    grid = OccupancyGrid.from_yaml(str(MAPS / f'{name}.yaml'))
    boxes = grid_boxes(grid, seal_radius=0.105)
    occupied = int(np.count_nonzero(grid.data >= 65))
    assert len(boxes) < 0.2 * occupied  # measured: 17.6% (tb3_sandbox), 3.8% (warehouse)
    rng = np.random.default_rng(0)

    def inside(cells):
        p = grid.cell_to_world(cells[:, ::-1])
        hit = np.zeros(len(p), dtype=bool)
        for cx, cy, sx, sy, _ in boxes:
            hit |= (np.abs(p[:, 0] - cx) < sx / 2) & (np.abs(p[:, 1] - cy) < sy / 2)
        return hit

    # No cell where the robot fits is inside a box (only sealed pockets may be).
    free = np.argwhere(grid.free_mask() & (grid.clearance() >= 0.105))
    assert not inside(free[rng.integers(len(free), size=3000)]).any()
    # Every blocked cell next to a cell where the robot fits is inside a box.
    blocked = grid.blocked()
    labels, _ = ndimage.label(~blocked)
    roomy = np.unique(labels[grid.free_mask() & (grid.clearance() >= 0.105)])
    open_free = np.isin(labels, roomy[roomy > 0])
    near_free = np.zeros_like(blocked)
    near_free[1:-1, 1:-1] = (open_free[:-2, 1:-1] | open_free[2:, 1:-1]
                             | open_free[1:-1, :-2] | open_free[1:-1, 2:])
    edge = np.argwhere(blocked & near_free)
    assert inside(edge[rng.integers(len(edge), size=3000)]).all()
