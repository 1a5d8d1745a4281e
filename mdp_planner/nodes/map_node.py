"""map_node: serves the map, the keepout mask and the probabilistic roadmap (all latched).

``map``, ``keepout_mask`` (nav_msgs/OccupancyGrid) and ``roadmap``
(visualization_msgs/MarkerArray, DESIGN.md's contract) are reliable + transient_local. A
new ``yaml_filename`` that cannot be loaded is rejected with the reason and the old map
stays; the roadmap is rebuilt off the executor thread after every map or roadmap change.
"""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
from nav_msgs.msg import OccupancyGrid as OccupancyGridMsg
from rclpy.node import Node
from visualization_msgs.msg import MarkerArray

from mdp_planner import package_paths
from mdp_planner.core.occupancy import MapLoadError, OccupancyGrid
from mdp_planner.core.roadmap import (CONNECTIONS, DEFAULT_SAMPLER, NARROW_FRACTION,
                                      PASSAGE_WIDTH, SAMPLERS, build_prm)
from mdp_planner.nodes.conversions import grid_to_msg, roadmap_to_markers
from mdp_planner.nodes.parameters import Param, ParameterSet
from mdp_planner.nodes.qos import LATCHED
from mdp_planner.nodes.spin import spin_node

MAP_PARAMS = {'yaml_filename', 'keepout_filename', 'frame_id'}
AUTO_PER_SQRT_M2 = 200.0     # milestones per sqrt(m^2) of free space (n_samples_by_area)
AUTO_RANGE = (300, 20000)
N_SAMPLES = 2000             # fixed milestone count when n_samples_by_area is false


def auto_samples(grid: OccupancyGrid, robot_radius: float, allow_unknown: bool) -> int:
    """Milestone count that grows with the square root of the free area [m^2].

    Large maps are mostly open space where few milestones do; small maps need a dense
    roadmap so the decision layer has detours (tb3_sandbox: ~14 m^2 -> 740, warehouse:
    ~1200 m^2 -> 6900).
    """
    free = grid.inflate(robot_radius, allow_unknown).free_mask(allow_unknown).sum()
    area = float(free) * grid.resolution ** 2
    return int(np.clip(AUTO_PER_SQRT_M2 * np.sqrt(area), *AUTO_RANGE))


class MapNode(Node):
    """Load maps from map_server YAML files, publish them and the roadmap built over them."""

    def __init__(self, **kwargs):
        super().__init__('map_node', **kwargs)
        self._loaded = {}          # path -> OccupancyGrid, filled by the on-set check
        self._lock = threading.Lock()
        self._generation = 0       # a newer build makes older results stale
        self._worker = ThreadPoolExecutor(max_workers=1, thread_name_prefix='roadmap')
        self.grid = None
        self.keepout = None
        self.roadmap = None
        self._declared = False     # parameter file errors are logged by ParameterSet itself
        self.map_pub = self.create_publisher(OccupancyGridMsg, 'map', LATCHED)
        self.keepout_pub = self.create_publisher(OccupancyGridMsg, 'keepout_mask', LATCHED)
        self.roadmap_pub = self.create_publisher(MarkerArray, 'roadmap', LATCHED)
        self.params = ParameterSet(self, [
            Param('yaml_filename', '', 'Nav2 map_server YAML of the map; empty = the embedded '
                  'default map (TurtleBot3 sandbox)',
                  check=lambda v: self._check_map('yaml_filename', v)),
            Param('keepout_filename', '', 'Nav2 keepout-filter mask YAML (same format as a '
                  'map: occupied = keep out); empty = none',
                  check=lambda v: self._check_map('keepout_filename', v) if v.strip() else None),
            Param('frame_id', 'map', 'Frame of the published map and roadmap',
                  check=lambda v: None if v.strip() else 'must not be empty'),
            Param('robot_radius', 0.2, 'Robot radius [m] the roadmap inflates obstacles by',
                  low=0.0, high=5.0),
            Param('allow_unknown', False, 'Let the roadmap cross unknown cells'),
            Param('n_samples_by_area', True, 'Milestone count follows the free area, '
                  f'{AUTO_PER_SQRT_M2:.0f} x sqrt(free m^2) within {AUTO_RANGE}; '
                  'false = exactly n_samples'),
            Param('n_samples', N_SAMPLES, 'Roadmap milestones to sample when '
                  'n_samples_by_area is false', low=1, high=1_000_000),
            Param('k_neighbors', 10, 'Neighbours each milestone tries to connect to (knn)',
                  low=1, high=100),
            Param('connection', 'knn', 'Connection rule: k nearest, or PRM* '
                  '(k = e(1 + 1/d) log n, Karaman & Frazzoli 2011)',
                  choices=CONNECTIONS),
            Param('sampler', DEFAULT_SAMPLER, 'Milestone sampler; passage, bridge and gaussian '
                  'add milestones in doors and narrow corridors', choices=SAMPLERS),
            Param('narrow_fraction', NARROW_FRACTION, 'Share of milestones the narrow-passage '
                  'sampler places', low=0.0, high=1.0),
            Param('passage_width', PASSAGE_WIDTH, 'Free width [m] (after inflation) at or '
                  'below which space counts as a narrow passage', low=0.05, high=10.0),
            Param('use_cache', True, 'Reuse a roadmap built before for the same map and '
                  'parameters ($XDG_CACHE_HOME or ~/.cache, then mdp_planner/roadmaps)'),
            Param('max_edge_length', 5.0, 'Longest roadmap edge [m]', low=0.01, high=1000.0),
            Param('seed', 0, 'Random seed of the roadmap (same seed, same roadmap)',
                  low=0, high=2**31 - 1),
        ], on_change=self._on_params_changed)
        self._declared = True
        self._warn_ignored_n_samples()
        self._load_maps()
        self._schedule_roadmap()

    # ------------------------------------------------------------------ parameters
    def _resolve(self, path: str) -> str:
        return str(package_paths.default_map()) if path.strip() == '' else path

    def _check_map(self, name: str, path: str):
        """Load the file now so a bad one is rejected with its reason (and never applied)."""
        resolved = self._resolve(path)
        try:
            self._loaded[resolved] = OccupancyGrid.from_yaml(resolved)
        except (MapLoadError, OSError) as exc:
            if self._declared:
                # A runtime `ros2 param set` shows the reason only to its caller; the
                # node's own log is where an operator looks when the map did not change.
                self.get_logger().error(
                    f'rejected {name}={path!r}: {exc}; still serving {self._serving(name)}')
            return str(exc)
        return None

    def _serving(self, name: str) -> str:
        if name == 'keepout_filename':
            current = self.params['keepout_filename']
            return f'the keepout mask {current}' if current.strip() else 'no keepout mask'
        return f'the map {self._resolve(self.params["yaml_filename"])}'

    def _warn_ignored_n_samples(self, explicit=False):
        """Say so when n_samples was set (``explicit``, or not the default) but has no effect."""
        changed = explicit or self.params['n_samples'] != N_SAMPLES
        if self.params['n_samples_by_area'] and changed:
            self.get_logger().warning(
                f'n_samples={self.params["n_samples"]} has no effect while '
                'n_samples_by_area is true')

    def _on_params_changed(self, names: set):
        if 'n_samples' in names:
            self._warn_ignored_n_samples(explicit=True)
        if names & MAP_PARAMS:
            self._load_maps()
        self._schedule_roadmap()

    # ------------------------------------------------------------------ maps
    def _take(self, path: str):
        resolved = self._resolve(path)
        grid = self._loaded.pop(resolved, None)
        return grid if grid is not None else OccupancyGrid.from_yaml(resolved)

    def _load_maps(self):
        try:
            self._publish_maps()
        finally:
            # A set request rejected after its map check passed left its grid here; a later
            # request for the same path must read the file again, not this stale copy.
            self._loaded.clear()

    def _publish_maps(self):
        frame = self.params['frame_id']
        stamp = self.get_clock().now().to_msg()
        try:
            grid = self._take(self.params['yaml_filename'])
        except (MapLoadError, OSError) as exc:
            self.get_logger().error(f'cannot load map: {exc}; keeping the previous map')
            return
        self.grid = grid
        self.map_pub.publish(grid_to_msg(grid, frame, stamp))
        counts = [int((grid.data == v).sum()) for v in (0, 100, -1)]
        self.get_logger().info(
            f'published map {self._resolve(self.params["yaml_filename"])}: '
            f'{grid.width} x {grid.height} cells at {grid.resolution} m, origin '
            f'{grid.origin[:2]}, free/occupied/unknown cells {counts}')
        keepout_path = self.params['keepout_filename']
        if keepout_path.strip():
            try:
                self.keepout = self._take(keepout_path)
            except (MapLoadError, OSError) as exc:
                self.get_logger().error(f'cannot load keepout mask: {exc}')
                return
            self.keepout_pub.publish(grid_to_msg(self.keepout, frame, stamp))
            self.get_logger().info(f'published keepout mask {keepout_path}')

    # ------------------------------------------------------------------ roadmap
    def _schedule_roadmap(self):
        if self.grid is None:
            return
        with self._lock:
            self._generation += 1
            generation = self._generation
        self._worker.submit(self._build_roadmap, generation, self.grid, dict(self.params.values))

    def _build_roadmap(self, generation, grid, values):
        try:
            t0 = time.perf_counter()
            n = values['n_samples']
            if values['n_samples_by_area']:
                n = auto_samples(grid, values['robot_radius'], values['allow_unknown'])
            roadmap = build_prm(
                grid, n_samples=n, k=values['k_neighbors'],
                robot_radius=values['robot_radius'], seed=values['seed'],
                connection=values['connection'], sampler=values['sampler'],
                max_edge_length=values['max_edge_length'],
                allow_unknown=values['allow_unknown'],
                narrow_fraction=values['narrow_fraction'],
                passage_width=values['passage_width'], cache=values['use_cache'])
            elapsed = time.perf_counter() - t0
        except Exception as exc:  # a failed build must never kill the node
            self.get_logger().error(f'roadmap build failed: {exc}')
            return
        with self._lock:
            if generation != self._generation:
                return  # a newer map or parameter set is already being built
            self.roadmap = roadmap
        if len(roadmap.nodes) == 0:
            self.get_logger().warning('the map has no free space for the robot: '
                                      'publishing an empty roadmap')
        msg = roadmap_to_markers(roadmap.nodes, roadmap.edges, values['frame_id'],
                                 self.get_clock().now().to_msg())
        self.roadmap_pub.publish(msg)
        n_comp = len(np.unique(roadmap.components())) if len(roadmap.nodes) else 0
        self.get_logger().info(
            f'published roadmap: {len(roadmap.nodes)} nodes, {len(roadmap.edges)} edges, '
            f'{n_comp} components, built in {elapsed * 1000:.0f} ms')

    def destroy_node(self):
        self._worker.shutdown(wait=False, cancel_futures=True)
        return super().destroy_node()


def main(args=None):
    """Run map_node until interrupted."""
    spin_node(MapNode, args)


if __name__ == '__main__':
    main()
