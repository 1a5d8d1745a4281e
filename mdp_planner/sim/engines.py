"""World's geometry engines: the robot's signed distance to everything and lidar ray casts.

:class:`PlanarEngine` answers with exact numpy geometry on boxes; :class:`BulletEngine`
is the pybullet reference. Both also know walkers: upright cylinders (exact circles for
planar, cylinder bodies moved each step for bullet). They agree ray by ray and to
micrometres in the signed distance (``test_world.py`` compares them), except for a robot
centre inside a wall:
bullet reads the exact depth from the grid, planar the depth in its deepest box, and free
where no box reaches (deep inside a solid region, which needs no boxes).
"""

from __future__ import annotations

import math
from typing import Optional

import numpy as np

from mdp_planner.sim.robot import TWO_PI, LidarConfig, RobotConfig
from mdp_planner.sim.walkers import WALKER_HEIGHT
from mdp_planner.sim.walls import GridWalls, wall_mesh

ROBOT_GROUP = 4  # pybullet collision group of the robot; static bodies are group 2
RAY_MASK = 3  # rays hit default (1) and static (2) groups, never the robot (4)


class PlanarEngine:
    """Exact 2-D queries on boxes and circles with numpy: signed distance and ray casts."""

    def __init__(self, radius: float, range_max: float):
        self.radius = radius
        self.range_max = range_max
        self._static = np.zeros((0, 5))
        self._blockers = np.zeros((0, 5))
        self._walkers = np.zeros((0, 2))
        self._walker_radius = 0.0
        self._table_key = None
        self._rebuild()

    def set_static(self, boxes: np.ndarray, walls=None):
        # ``walls`` is the bullet engine's mesh; the grid reaches this engine as boxes.
        self._static = np.asarray(boxes, dtype=np.float64).reshape(-1, 5)
        self._rebuild()

    @property
    def static_bodies(self) -> int:
        """Static boxes (numpy arrays, the planar engine's bodies)."""
        return len(self._static)

    def set_blockers(self, boxes: np.ndarray):
        self._blockers = np.asarray(boxes, dtype=np.float64).reshape(-1, 5)
        self._rebuild()

    def set_walkers(self, xy: np.ndarray, radius: float):
        """Place the walkers: (N, 2) centres [m] of upright cylinders of ``radius`` [m]."""
        self._walkers = np.array(xy, dtype=np.float64).reshape(-1, 2)
        self._walker_radius = float(radius)

    def _rebuild(self):
        b = np.concatenate([self._static, self._blockers])
        self._cx, self._cy = b[:, 0].copy(), b[:, 1].copy()
        self._hx, self._hy = b[:, 2] / 2.0, b[:, 3] / 2.0
        self._c, self._s = np.cos(b[:, 4]), np.sin(b[:, 4])
        self._aligned = bool(np.all(b[:, 4] == 0.0))

    def _local(self, x, y):
        dx, dy = x - self._cx, y - self._cy
        if self._aligned:
            return dx, dy
        return self._c * dx + self._s * dy, -self._s * dx + self._c * dy

    def signed_distance(self, x: float, y: float) -> float:
        """Distance [m] from the robot's surface to the nearest box or walker; < 0 inside."""
        best = math.inf
        if len(self._walkers):
            w = self._walkers
            best = float(np.hypot(w[:, 0] - x, w[:, 1] - y).min()) - self._walker_radius
        if len(self._cx) == 0:
            return best - self.radius
        lx, ly = self._local(x, y)
        qx = np.abs(lx) - self._hx
        qy = np.abs(ly) - self._hy
        out = np.hypot(np.maximum(qx, 0.0), np.maximum(qy, 0.0))
        inside = np.minimum(np.maximum(qx, qy), 0.0)
        return min(float((out + inside).min()), best) - self.radius

    def cast(self, x: float, y: float, angle0: float, increment: float, n: int,
             full_circle: bool = True) -> np.ndarray:
        """First-hit distances [m] of ``n`` rays from (x, y); inf beyond ``range_max``.

        Ray k points at map-frame angle ``angle0 + k * increment`` [rad].

        Each box within range is tested only against the rays inside the angle its
        corners subtend (a full circle of rays is indexed modulo ``n``), so the cost
        grows with the (ray, box) pairs that can hit, not with rays times boxes. Walkers
        are circles, tested the same way (:meth:`_cast_walkers`).
        """
        result = np.full(n, np.inf)
        if n and len(self._cx):
            self._cast_boxes(result, x, y, angle0, increment, full_circle)
        if n and len(self._walkers):
            self._cast_walkers(result, x, y, angle0, increment, full_circle)
        result[result > self.range_max] = np.inf
        return result

    def _cast_boxes(self, result, x, y, angle0, increment, full_circle):
        """Lower ``result`` (n,) to each ray's first hit [m] on a box."""
        n = len(result)
        lx, ly = self._local(x, y)
        qx = np.abs(lx) - self._hx
        qy = np.abs(ly) - self._hy
        near = np.flatnonzero(np.hypot(np.maximum(qx, 0.0), np.maximum(qy, 0.0))
                              <= self.range_max)
        if len(near) == 0:
            return
        inside = (qx[near] <= 0.0) & (qy[near] <= 0.0)
        lx, ly, hx, hy = lx[near], ly[near], self._hx[near], self._hy[near]
        # Angles of the four corners seen from (x, y), relative to the centre's direction
        # (box frame: the box's own yaw is added back after).
        xs = np.empty((len(near), 1, 2))
        ys = np.empty((len(near), 2, 1))
        xs[:, 0, 0], xs[:, 0, 1] = -hx - lx, hx - lx
        ys[:, 0, 0], ys[:, 1, 0] = -hy - ly, hy - ly
        centre = np.arctan2(-ly, -lx)
        rel = np.arctan2(ys, xs).reshape(-1, 4) - centre[:, None]
        rel = (rel + np.pi) % TWO_PI - np.pi
        base = centre - angle0
        if not self._aligned:
            base = base + np.arctan2(self._s[near], self._c[near])
        k0 = np.ceil((base + rel.min(axis=1)) / increment - 1e-9).astype(np.int64)
        k1 = np.floor((base + rel.max(axis=1)) / increment + 1e-9).astype(np.int64)
        k0[inside], k1[inside] = 0, n - 1
        if full_circle:
            k1 = np.minimum(k1, k0 + n - 1)
        else:
            k0[:], k1[:] = 0, n - 1  # a partial fan (rare): every ray against every near box
        count = np.maximum(k1 - k0 + 1, 0)
        total = int(count.sum())
        if total == 0:
            return
        box = np.repeat(np.arange(len(near)), count)
        k = np.arange(total) + np.repeat(k0 - (np.cumsum(count) - count), count)
        if full_circle:
            k %= n
        # Beam directions from a cached table: cos(angle0 + k inc) by the sum formula.
        ct, st = self._table(increment, n)
        c0, s0 = math.cos(angle0), math.sin(angle0)
        ca, sa = (c0 * ct - s0 * st)[k], (s0 * ct + c0 * st)[k]
        if self._aligned:
            dx, dy = ca, sa
        else:
            cb, sb = self._c[near][box], self._s[near][box]
            dx, dy = ca * cb + sa * sb, sa * cb - ca * sb
        ox, oy, bx, by = lx[box], ly[box], hx[box], hy[box]
        with np.errstate(divide='ignore', invalid='ignore'):
            ix, iy = 1.0 / dx, 1.0 / dy
            t1x, t2x = (-bx - ox) * ix, (bx - ox) * ix
            t1y, t2y = (-by - oy) * iy, (by - oy) * iy
            # fmin/fmax skip the NaN of a ray lying exactly on a slab face.
            tmin = np.fmax(np.fmin(t1x, t2x), np.fmin(t1y, t2y))
            tmax = np.fmin(np.fmax(t1x, t2x), np.fmax(t1y, t2y))
        tmin[(tmax < tmin) | (tmax < 0.0)] = np.inf
        np.minimum.at(result, k, np.maximum(tmin, 0.0))

    def _cast_walkers(self, result, x, y, angle0, increment, full_circle):
        """Lower ``result`` (n,) to each ray's first hit [m] on a walker circle."""
        n = len(result)
        r = self._walker_radius
        cx, cy = self._walkers[:, 0] - x, self._walkers[:, 1] - y
        d = np.hypot(cx, cy)
        if np.any(d <= r):
            result[:] = 0.0  # inside a walker, as inside a box
            return
        near = np.flatnonzero(d - r <= self.range_max)
        if len(near) == 0:
            return
        cx, cy, d = cx[near], cy[near], d[near]
        if full_circle:
            # Rays within the angle the circle subtends, indexed modulo n.
            half = np.arcsin(r / d)
            base = np.arctan2(cy, cx) - angle0
            k0 = np.ceil((base - half) / increment - 1e-9).astype(np.int64)
            k1 = np.minimum(np.floor((base + half) / increment + 1e-9).astype(np.int64),
                            k0 + n - 1)
        else:
            k0, k1 = np.zeros(len(near), np.int64), np.full(len(near), n - 1)
        count = np.maximum(k1 - k0 + 1, 0)
        total = int(count.sum())
        if total == 0:
            return
        who = np.repeat(np.arange(len(near)), count)
        k = (np.arange(total) + np.repeat(k0 - (np.cumsum(count) - count), count)) % n
        ct, st = self._table(increment, n)
        c0, s0 = math.cos(angle0), math.sin(angle0)
        ca, sa = (c0 * ct - s0 * st)[k], (s0 * ct + c0 * st)[k]
        b = ca * cx[who] + sa * cy[who]  # distance along the ray to the centre's foot
        disc = r * r - d[who] ** 2 + b * b
        t = np.where((disc >= 0.0) & (b > 0.0), b - np.sqrt(np.maximum(disc, 0.0)), np.inf)
        np.minimum.at(result, k, t)

    def _table(self, increment: float, n: int):
        key = (increment, n)
        if self._table_key != key:
            a = increment * np.arange(n)
            self._table_key, self._table_value = key, (np.cos(a), np.sin(a))
        return self._table_value

    def close(self):
        pass


class BulletEngine:
    """The same queries through a private pybullet DIRECT client.

    The walls of a grid (:class:`GridWalls`) are one static concave triangle mesh: one
    pybullet body per map however many cells it has, and rays hit the exact cell faces
    with no seams between neighbouring boxes to slip through. Other static boxes and the
    blockers are one box body each (pybullet keeps only 16 children of a compound shape);
    each walker is a cylinder body, teleported to its position every step.
    The mesh is only walls, so two things come from the grid instead: a robot centre in a
    blocked cell reads the exact depth to the nearest wall (the mesh would read free deep
    inside, or the push-out through the far side near a face), and its scan is all zeros,
    as when inside a box. pybullet reports distances to a mesh ``MESH_MARGIN`` short (its
    collision margin); that is added back.

    Bullet's ray-triangle test accepts hits up to 1e-4 of a triangle's size beyond its
    edges, so a ray passing a convex corner closer than that reads the corner: on the
    real maps about 1 ray in 20,000, the hit within 0.2 mm of the corner, never farther
    than the exact geometry (rays do not leak between faces: they share vertices).

    A whole-world contact pass costs time per body, so the signed distance asks
    ``getClosestPoints`` about the mesh and the boxes whose bounding box is within reach.

    Walker cylinders: ``getClosestPoints`` reads the exact distance (to a micrometre), but
    bullet's convex ray cast finds a cylinder's surface only to about 1 mm (its GJK
    tolerance): a range within 1 mm of the exact one through the middle of a walker, up
    to 2 cm off at grazing incidence, and a ray passing within 1 mm outside may hit.
    """

    QUERY = 0.05  # [m] getClosestPoints distance: anything farther reads as this
    MESH_MARGIN = 1e-3  # [m] pybullet's triangle-mesh collision margin
    MESH_SEGMENTS = 32768  # wall segments per mesh: 4 vertices and 6 indices each at most,
    # within pybullet's limits of 131072 vertices and 524288 indices per collision shape

    def __init__(self, robot: RobotConfig, lidar: LidarConfig, wall_height: float):
        import pybullet
        self._p = pybullet
        self.client = pybullet.connect(pybullet.DIRECT)
        self.radius = robot.radius
        self._robot_height = robot.height
        self.range_max = lidar.range_max
        self._wall_height = wall_height
        self._z = lidar.height
        self._walls = None
        self._blocker_boxes = np.zeros((0, 5))
        self._walker_xy = np.zeros((0, 2))
        self._walker_radius = 0.0
        self._start()

    def _start(self):
        """Fill the (empty) client with the robot; static bodies and blockers come after."""
        p, cid = self._p, self.client
        self._shapes = {}
        self._mesh = []
        self._static = ([], np.zeros((0, 4)))
        self._blockers = ([], np.zeros((0, 4)))
        self._walkers = ([], np.zeros((0, 4)))
        shape = p.createCollisionShape(p.GEOM_CYLINDER, radius=self.radius,
                                       height=self._robot_height, physicsClientId=cid)
        self._zc = self._robot_height / 2.0 + 1e-3  # off the floor: no floor contact
        # Mass > 0 so that pybullet treats it as dynamic; it is only ever teleported.
        self.robot = p.createMultiBody(1.0, shape, basePosition=[0.0, 0.0, self._zc],
                                       physicsClientId=cid)
        p.setCollisionFilterGroupMask(self.robot, -1, ROBOT_GROUP, RAY_MASK, physicsClientId=cid)

    @property
    def static_bodies(self) -> int:
        """Number of static pybullet bodies: wall meshes plus static boxes."""
        return len(self._mesh) + len(self._static[0])

    def _shape(self, sx: float, sy: float) -> int:
        key = (round(sx, 9), round(sy, 9))
        if key not in self._shapes:
            self._shapes[key] = self._p.createCollisionShape(
                self._p.GEOM_BOX, halfExtents=[sx / 2.0, sy / 2.0, self._wall_height / 2.0],
                physicsClientId=self.client)
        return self._shapes[key]

    def _bodies(self, boxes: np.ndarray):
        p, cid = self._p, self.client
        boxes = np.asarray(boxes, np.float64).reshape(-1, 5)
        ids = [p.createMultiBody(0.0, self._shape(sx, sy),
                                 basePosition=[cx, cy, self._wall_height / 2.0],
                                 baseOrientation=p.getQuaternionFromEuler([0.0, 0.0, yaw]),
                                 physicsClientId=cid)
               for cx, cy, sx, sy, yaw in boxes.tolist()]
        half = 0.5 * (np.abs(np.cos(boxes[:, 4:5])) * boxes[:, 2:4]
                      + np.abs(np.sin(boxes[:, 4:5])) * boxes[:, 3:1:-1])
        aabb = np.concatenate([boxes[:, :2] - half, boxes[:, :2] + half], axis=1)
        return ids, aabb

    def _meshes(self, segments: np.ndarray) -> list:
        p, cid = self._p, self.client
        if len(segments) > self.MESH_SEGMENTS:
            # Slices along x keep each mesh's bounding box, and so its broadphase, small.
            segments = segments[np.argsort(segments[:, 0] + segments[:, 2], kind='stable')]
        ids = []
        for k in range(0, len(segments), self.MESH_SEGMENTS):
            vertices, indices = wall_mesh(segments[k:k + self.MESH_SEGMENTS],
                                          self._wall_height)
            shape = p.createCollisionShape(p.GEOM_MESH, vertices=vertices.tolist(),
                                           indices=indices.tolist(),
                                           flags=p.GEOM_FORCE_CONCAVE_TRIMESH,
                                           physicsClientId=cid)
            ids.append(p.createMultiBody(0.0, shape, physicsClientId=cid))
        return ids

    def _remove(self, bodies):
        for b in bodies[0]:
            self._p.removeBody(b, physicsClientId=self.client)

    def set_static(self, boxes: np.ndarray, walls: Optional[GridWalls] = None):
        """Replace the static world: ``walls`` as meshes, ``boxes`` (N, 5) as box bodies."""
        # pybullet frees a mesh's memory only on a reset of the whole client (removeBody
        # leaks it: 0.7 MB per 2,000-quad mesh), so rebuild everything.
        self._p.resetSimulation(physicsClientId=self.client)
        self._start()
        self._walls = walls if walls is not None and len(walls.segments) else None
        if self._walls is not None:
            self._mesh = self._meshes(self._walls.segments)
        self._static = self._bodies(boxes)
        self._blockers = self._bodies(self._blocker_boxes)
        xy, self._walker_xy = self._walker_xy, np.zeros((0, 2))
        self.set_walkers(xy, self._walker_radius)

    def set_blockers(self, boxes: np.ndarray):
        self._remove(self._blockers)
        self._blocker_boxes = np.asarray(boxes, np.float64).reshape(-1, 5)
        self._blockers = self._bodies(self._blocker_boxes)

    def set_walkers(self, xy: np.ndarray, radius: float):
        """Place the walkers: (N, 2) centres [m] of upright cylinders of ``radius`` [m].

        The bodies are made when their number or radius changes, else only moved.
        """
        p, cid = self._p, self.client
        xy = np.array(xy, dtype=np.float64).reshape(-1, 2)
        ids = self._walkers[0]
        if len(xy) != len(ids) or radius != self._walker_radius:
            self._remove(self._walkers)
            shape = p.createCollisionShape(p.GEOM_CYLINDER, radius=radius,
                                           height=WALKER_HEIGHT, physicsClientId=cid)
            ids = [p.createMultiBody(0.0, shape, basePosition=[wx, wy, WALKER_HEIGHT / 2.0],
                                     physicsClientId=cid) for wx, wy in xy.tolist()]
            self._walker_xy = xy
            self._walker_radius = radius
        for body, (wx, wy), old in zip(ids, xy.tolist(), self._walker_xy.tolist()):
            if (wx, wy) != tuple(old):
                p.resetBasePositionAndOrientation(body, [wx, wy, WALKER_HEIGHT / 2.0],
                                                  [0.0, 0.0, 0.0, 1.0], physicsClientId=cid)
        self._walker_xy = xy
        self._walkers = (ids, np.concatenate([xy - radius, xy + radius], axis=1))

    def _solid(self, x: float, y: float) -> bool:
        return self._walls is not None and self._walls.solid(x, y)

    def signed_distance(self, x: float, y: float) -> float:
        reach = self.radius + self.QUERY
        near = []
        for ids, aabb in (self._static, self._blockers, self._walkers):
            hit = np.flatnonzero((aabb[:, 0] - reach <= x) & (x <= aabb[:, 2] + reach)
                                 & (aabb[:, 1] - reach <= y) & (y <= aabb[:, 3] + reach))
            near.extend(ids[i] for i in hit.tolist())
        best, mesh = self.QUERY, self._mesh
        if self._solid(x, y):
            best, mesh = -self.radius - self._walls.distance(x, y), []
        if not (near or mesh):
            return best
        p, cid = self._p, self.client
        p.resetBasePositionAndOrientation(self.robot, [x, y, self._zc], [0, 0, 0, 1],
                                          physicsClientId=cid)
        for body in mesh:
            for cp in p.getClosestPoints(self.robot, body, self.QUERY, physicsClientId=cid):
                best = min(best, cp[8] + self.MESH_MARGIN)
        for body in near:
            for cp in p.getClosestPoints(self.robot, body, self.QUERY, physicsClientId=cid):
                best = min(best, cp[8])
        return best

    def cast(self, x: float, y: float, angle0: float, increment: float, n: int,
             full_circle: bool = True) -> np.ndarray:
        w = self._walker_xy
        if self._solid(x, y) or (len(w) and np.hypot(w[:, 0] - x, w[:, 1] - y).min()
                                 <= self._walker_radius):
            return np.zeros(n)  # a ray from inside a body reads nothing: as planar, zeros
        angles = angle0 + increment * np.arange(n)
        z = self._z
        r = self.range_max
        start = [[x, y, z]] * n
        end = np.stack([x + r * np.cos(angles), y + r * np.sin(angles), np.full(n, z)], 1)
        hits = self._p.rayTestBatch(start, end.tolist(), collisionFilterMask=RAY_MASK,
                                    physicsClientId=self.client)
        frac = np.fromiter((h[2] if h[0] >= 0 else np.inf for h in hits), np.float64, n)
        return frac * r

    def close(self):
        if self.client is not None:
            try:
                self._p.disconnect(physicsClientId=self.client)
            except Exception:  # noqa: BLE001 - already gone at interpreter exit
                pass
            self.client = None
