"""The simulated world: kinematics, limits, lidar geometry, contacts, blockers, determinism."""

import math

import numpy as np
import pytest
from scipy import ndimage

from conftest import MAPS
from mdp_planner.core.occupancy import OccupancyGrid
from mdp_planner.sim.engines import BulletEngine, PlanarEngine
from mdp_planner.sim.robot import LidarConfig, RobotConfig
from mdp_planner.sim.walls import (GridWalls, blocked_cells, grid_boxes, merge_rectangles,
                                   wall_segments)
from mdp_planner.sim.world import World

ENGINES = ['bullet', 'planar']
RES = 0.05
# The real maps (Nav2 keepout masks are not worlds).
REAL_MAPS = sorted(p.stem for p in MAPS.glob('*.yaml') if not p.stem.endswith('_keepout'))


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


@pytest.mark.parametrize('engine', ENGINES)
def test_blockers_appear_move_and_go(engine):
    world = World(room(), engine=engine)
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
    # A new map keeps the blockers (the bullet engine rebuilds its whole client).
    world.set_map(room(wall_x=2.0))
    assert world.scan()[0] == pytest.approx(0.9, abs=1e-5)
    assert world.scan()[180] == pytest.approx(1.0, abs=1e-5)
    world.close()


@pytest.mark.parametrize('engine', ENGINES)
def test_blocker_dropped_on_robot_lets_it_escape(engine):
    world = World(room(), engine=engine)
    world.reset((0.0, 0.0, 0.0))
    world.add_blocker(0.1, 0.0, size=(0.2, 0.2))
    assert world.clearance() < 0.0
    drive(world, -0.2, 0.0, 2.0)  # backing out does not deepen the overlap
    assert world.x < -0.2 and world.clearance() > 0.0


@pytest.mark.parametrize('engine', ENGINES)
def test_determinism_with_noise(engine):
    lidar = LidarConfig(noise_std=0.01)
    runs = []
    for seed in (7, 7, 8):
        world = World(room(wall_x=2.0), lidar=lidar, engine=engine, seed=seed)
        world.reset((0.0, 0.5, 0.3))
        poses, scans = [], []
        for k in range(300):
            world.set_command(0.22 * math.sin(k / 20.0), 1.5 * math.cos(k / 15.0))
            world.step(0.02)
            poses.append(world.pose)
            scans.append(world.scan())
        runs.append((np.array(poses), np.array(scans)))
        world.close()
    assert np.array_equal(runs[0][0], runs[1][0]) and np.array_equal(runs[0][1], runs[1][1])
    assert np.array_equal(runs[0][0], runs[2][0])  # noise never moves the robot
    assert not np.array_equal(runs[0][1], runs[2][1])  # another seed, other noise


def real_map(name):
    return OccupancyGrid.from_yaml(str(MAPS / f'{name}.yaml'))


@pytest.mark.parametrize('name', REAL_MAPS)
def test_static_bodies_on_real_maps(name):
    grid = real_map(name)
    world = World(grid, engine='bullet')
    occupied = int(np.count_nonzero(grid.data >= 65))
    # Target: at most 5% of the occupied cells. The wall mesh is one body on every
    # real map (an exact box cover cannot get there: 17.6% on tb3_sandbox).
    assert world.static_bodies <= 0.05 * occupied
    assert world.static_bodies == 1 and len(world.static_boxes) == 0
    blocked = world.walls.blocked  # the grid's blocked cells and sealed pockets, and a ring
    assert np.array_equal(blocked[1:-1, 1:-1],
                          blocked_cells(grid, border=False, seal_radius=world.robot.radius))
    assert blocked[[0, -1]].all() and blocked[:, [0, -1]].all()
    world.close()


def poses_in(grid, n, rng, clearance=0.2):
    cells = np.argwhere(grid.clearance() > clearance)
    xy = grid.cell_to_world(cells[rng.integers(len(cells), size=n)][:, ::-1])
    xy = xy + rng.uniform(-0.4, 0.4, xy.shape) * grid.resolution
    return [(x, y, rng.uniform(-math.pi, math.pi)) for x, y in xy]


@pytest.mark.parametrize('name', ['tb3_sandbox', 'depot'])
def test_bullet_lidar_matches_planar_ray_by_ray(name):
    grid = real_map(name)
    bullet, planar = World(grid, engine='bullet'), World(grid, engine='planar')
    corners = np.concatenate([bullet.walls.segments[:, :2], bullet.walls.segments[:, 2:]])
    rng = np.random.default_rng(0)
    rays = grazes = 0
    for pose in poses_in(grid, 100, rng):
        bullet.reset(pose)
        planar.reset(pose)
        a, b = bullet.scan().astype(float), planar.scan().astype(float)
        with np.errstate(invalid='ignore'):
            agree = (np.abs(a - b) <= grid.resolution) | (np.isinf(a) & np.isinf(b))
        rays += len(a)
        for k in np.flatnonzero(~agree):
            # The one documented exception: a ray grazing a convex corner within Bullet's
            # edge tolerance reads the corner. It is never farther than the exact range
            # (no ray leaks through the walls) and its hit point is on a corner.
            assert a[k] < b[k]
            angle = pose[2] + bullet.scan_angles[k]
            hit = np.array([pose[0] + a[k] * math.cos(angle), pose[1] + a[k] * math.sin(angle)])
            assert np.hypot(*(corners - hit).T).min() < 1e-3
            grazes += 1
    assert grazes <= 5e-4 * rays  # measured: 8 and 3 of 180,000
    bullet.close()


@pytest.mark.parametrize('name', ['tb3_sandbox', 'depot'])
def test_bullet_signed_distance_matches_planar(name):
    grid = real_map(name)
    bullet, planar = World(grid, engine='bullet'), World(grid, engine='planar')
    rng = np.random.default_rng(1)
    # Points within 0.2 m of the walls, on both sides.
    seg = bullet.walls.segments[rng.integers(len(bullet.walls.segments), size=800)]
    t = rng.random((800, 1))
    pts = seg[:, :2] + t * (seg[:, 2:] - seg[:, :2]) + rng.uniform(-0.2, 0.2, (800, 2))
    solid = np.array([bullet.walls.solid(x, y) for x, y in pts])
    assert 0 < solid.sum() < len(pts)
    a = np.array([bullet._engine.signed_distance(x, y) for x, y in pts])
    b = np.array([planar._engine.signed_distance(x, y) for x, y in pts])
    assert (b[~solid] < 0.0).sum() > 100  # plenty of overlaps with the centre outside
    # Centre outside the walls: the mesh (margin added back) is exact, capped at QUERY.
    assert np.allclose(a[~solid], np.minimum(b[~solid], BulletEngine.QUERY), atol=1e-4)
    # Centre inside: exact depth to the nearest wall, at least any single box's depth.
    assert np.all(a[solid] < -bullet.robot.radius) and np.all(a[solid] <= b[solid] + 1e-9)
    bullet.close()


def test_bullet_robot_inside_solid():
    # Deep in tb3_sandbox's unknown, where the mesh alone reads free (and the planar
    # engine's boxes, which cover only blocked cells next to free ones, too).
    grid = real_map('tb3_sandbox')
    world = World(grid, engine='bullet')
    depth = ndimage.distance_transform_edt(world.walls.blocked) * grid.resolution
    r, c = np.argwhere(depth > 1.0)[0]
    x, y = grid.cell_to_world([[c - 1, r - 1]])[0]  # the mask has the map-edge ring
    world.reset((x, y, 0.0))
    assert world.clearance() < -world.robot.radius - 0.9
    planar = World(grid, engine='planar')
    planar.reset((x, y, 0.0))
    assert planar.clearance() > 0.0  # no box this deep: the planar engine reads free
    assert np.all(world.scan() == world.lidar.range_min)
    # It may only move in ways that do not take it deeper.
    depths = [world.clearance()]
    for sign in (1.0, -1.0):
        world.set_command(0.22 * sign, 0.5)
        for _ in range(100):
            world.step()
            depths.append(world.clearance())
    assert np.all(np.diff(depths) >= -1e-9) and depths[-1] > depths[0]
    world.close()


@pytest.mark.parametrize('name', ['tb3_sandbox', 'depot'])
def test_bullet_drives_like_planar_on_a_real_map(name):
    grid = real_map(name)
    exact = PlanarEngine(0.105, 3.5)
    exact.set_static(grid_boxes(grid, seal_radius=0.105))
    rng = np.random.default_rng(1)
    clearance = grid.clearance()
    cells = np.argwhere((clearance > 0.3) & (clearance < 0.5))  # starts near the walls
    xy = grid.cell_to_world(cells[rng.integers(len(cells), size=4)][:, ::-1])
    poses = [(x, y, rng.uniform(-math.pi, math.pi)) for x, y in xy]
    cmds = np.column_stack([rng.uniform(0.1, 0.22, 400), rng.uniform(-0.5, 0.5, 400)])
    runs = {}
    for engine in ENGINES:
        world = World(grid, engine=engine)
        trajectory, contacts = [], []
        for pose in poses:
            world.reset(pose)
            for v, omega in cmds:
                world.set_command(v, omega)
                world.step(0.02)
                trajectory.append(world.pose)
                # Never inside a wall, by the exact geometry (bullet: within 10 um).
                assert exact.signed_distance(world.x, world.y) > -1e-5
            contacts.append(world.collisions)
        runs[engine] = np.array(trajectory), contacts
        world.close()
    assert sum(runs['bullet'][1]) > 0 and runs['bullet'][1] == runs['planar'][1]
    assert np.abs(runs['bullet'][0] - runs['planar'][0]).max() < 1e-4


def test_bullet_splits_a_large_mesh(monkeypatch):
    grid = real_map('tb3_sandbox')
    one = World(grid, engine='bullet')
    monkeypatch.setattr(BulletEngine, 'MESH_SEGMENTS', 50)
    split = World(grid, engine='bullet')
    assert split.static_bodies == math.ceil(len(split.walls.segments) / 50) > 1
    rng = np.random.default_rng(2)
    for pose in poses_in(grid, 10, rng):
        one.reset(pose)
        split.reset(pose)
        assert np.allclose(one.scan(), split.scan(), atol=1e-5)
        assert one.clearance() == pytest.approx(split.clearance(), abs=1e-6)
    one.close()
    split.close()


def test_wall_segments_are_the_merged_cell_faces():
    rng = np.random.default_rng(4)
    blocked = rng.random((30, 40)) < 0.4
    segs = wall_segments(blocked)
    # Every unit face between a blocked and a free cell, exactly once, and nothing else.
    faces = set()
    for u0, v0, u1, v1 in segs.tolist():
        assert (u0 == u1) != (v0 == v1) and u0 <= u1 and v0 <= v1
        for t in range(max(u1 - u0, v1 - v0)):
            face = (u0 + t, v0, 'h') if v0 == v1 else (u0, v0 + t, 'v')
            assert face not in faces
            faces.add(face)
    want = {(c, r + 1, 'h') for r, c in np.argwhere(blocked[1:] != blocked[:-1])}
    want |= {(c + 1, r, 'v') for r, c in np.argwhere(blocked[:, 1:] != blocked[:, :-1])}
    assert faces == want
    # Maximal: no two segments on one line touch end to end.
    ends = {}
    for u0, v0, u1, v1 in segs.tolist():
        kind = 'h' if v0 == v1 else 'v'
        for end in ((u0, v0), (u1, v1)):
            ends.setdefault((kind, end), 0)
            ends[(kind, end)] += 1
    assert max(ends.values()) == 1


def test_grid_walls_lookup():
    grid = room(wall_x=2.0)
    walls = GridWalls(grid)
    assert walls.solid(2.1, 0.0) and not walls.solid(1.9, 0.0)
    assert walls.solid(-1.01, 0.0) and walls.solid(100.0, 0.0)  # the map edge is solid
    assert walls.distance(2.05, 0.3) == pytest.approx(0.05)
    assert not GridWalls(grid, border=False).solid(100.0, 0.0)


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
    # The planar engine's boxes (not pybullet bodies): an exact axis-aligned cover cannot
    # reach 5% on these maps; measured 17.6% (tb3_sandbox), 3.8% (warehouse).
    assert len(boxes) < 0.2 * occupied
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
