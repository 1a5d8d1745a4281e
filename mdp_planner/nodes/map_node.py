"""map_node: serves the map, the keepout mask and the probabilistic roadmap (all latched).

``map``, ``keepout_mask`` (nav_msgs/OccupancyGrid) and ``roadmap``
(visualization_msgs/MarkerArray, DESIGN.md's contract) are reliable + transient_local. A
map that cannot be loaded at start-up stops the node with the reason. At run time a new
``yaml_filename`` / ``keepout_filename`` is checked in the set-parameters call (YAML and
image header, within limits) and decoded off the executor thread; a file that fails
either way leaves the old map served. The roadmap is rebuilt off the executor thread
after every map or roadmap change.
"""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
from nav_msgs.msg import OccupancyGrid as OccupancyGridMsg
from rclpy.node import Node
from rclpy.parameter import Parameter
from visualization_msgs.msg import MarkerArray

from mdp_planner import package_paths
from mdp_planner.core.occupancy import (MAX_CELLS, MAX_IMAGE_BYTES, MapFile, MapLimits,
                                        MapLoadError, OccupancyGrid)
from mdp_planner.core.roadmap import (CONNECTIONS, DEFAULT_SAMPLER, NARROW_FRACTION,
                                      PASSAGE_WIDTH, SAMPLERS, build_prm)
from mdp_planner.nodes.conversions import grid_to_msg, roadmap_to_markers
from mdp_planner.nodes.parameters import Param, ParameterError, ParameterSet
from mdp_planner.nodes.qos import LATCHED
from mdp_planner.nodes.spin import spin_node

MAP_FILES = {'yaml_filename', 'keepout_filename'}  # a change decodes the files again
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
        self._lock = threading.Lock()
        self._generation = 0       # a newer build makes older results stale
        self._worker = ThreadPoolExecutor(max_workers=1, thread_name_prefix='roadmap')
        self._loader = ThreadPoolExecutor(max_workers=1, thread_name_prefix='map_load')
        self._load_generation = 0  # a newer load request makes older results stale
        self._load_done = None     # (generation, paths, grids or error) from the loader
        self._reverting = False    # a failed load resets the file parameters: no reload
        self.grid = None
        self.keepout = None
        self.served = None         # (yaml_filename, keepout_filename) of the served maps
        self.roadmap = None
        self._declared = False     # parameter file errors are logged by ParameterSet itself
        self.map_pub = self.create_publisher(OccupancyGridMsg, 'map', LATCHED)
        self.keepout_pub = self.create_publisher(OccupancyGridMsg, 'keepout_mask', LATCHED)
        self.roadmap_pub = self.create_publisher(MarkerArray, 'roadmap', LATCHED)
        self._loaded_guard = self.create_guard_condition(self._on_load_done)
        try:
            self.params = ParameterSet(self, self._parameter_specs(),
                                       on_change=self._on_params_changed)
            self._declared = True
            self._warn_ignored_n_samples()
            paths = self._file_params()
            self._apply_maps(paths, self._decode(paths))
            self._schedule_roadmap()
        except (MapLoadError, ParameterError) as exc:
            if isinstance(exc, MapLoadError):  # ParameterSet logged its own errors
                self.get_logger().error(f'cannot load the map: {exc}; the node cannot start')
            # No silent fall back to the embedded map: the node does not start.
            self.destroy_node()
            raise

    def _parameter_specs(self):
        return [
            Param('max_map_cells', MAX_CELLS, 'Most cells a map or keepout image may have; a '
                  'larger file is rejected before it is decoded (applies to the files '
                  'loaded from then on)', low=1, high=2**40),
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
        ]

    # ------------------------------------------------------------------ parameters
    def _resolve(self, path: str) -> str:
        return str(package_paths.default_map()) if path.strip() == '' else path

    def _limits(self) -> MapLimits:
        if hasattr(self, 'params'):
            cells = self.params['max_map_cells']
        else:  # declaring: max_map_cells comes first, so the file checks see its value
            cells = (self.get_parameter('max_map_cells').value
                     if self.has_parameter('max_map_cells') else MAX_CELLS)
        # A larger cell limit must not be undone by the file size limit (16-bit, ASCII).
        return MapLimits(max_cells=cells, max_image_bytes=max(MAX_IMAGE_BYTES, 8 * cells))

    def _check_map(self, name: str, path: str):
        """Check the YAML and image header now (ms), so a bad file is rejected with its reason.

        The raster is decoded later, off the executor thread (see :meth:`_on_params_changed`).
        """
        try:
            MapFile.read(self._resolve(path), self._limits())
        except (MapLoadError, OSError) as exc:
            if self._declared:
                # A runtime `ros2 param set` shows the reason only to its caller; the
                # node's own log is where an operator looks when the map did not change.
                self.get_logger().error(
                    f'rejected {name}={path!r}: {exc}; still serving {self._serving(name)}')
            return str(exc)
        return None

    def _serving(self, name: str) -> str:
        yaml_filename, keepout = self.served or ('', '')
        if name == 'keepout_filename':
            return f'the keepout mask {keepout}' if keepout.strip() else 'no keepout mask'
        return f'the map {self._resolve(yaml_filename)}'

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
        if self._reverting:
            return  # the file parameters go back to what is served: nothing to load
        if names & MAP_FILES:
            self._request_load()
            names = names - MAP_FILES
        if 'frame_id' in names and self.served is not None:
            self._publish_maps()
        if names:
            self._schedule_roadmap()

    # ------------------------------------------------------------------ maps
    def _file_params(self):
        return self.params['yaml_filename'], self.params['keepout_filename']

    def _decode(self, paths):
        """``(map, keepout or None)`` decoded from the two file names; MapLoadError if bad."""
        limits = self._limits()
        yaml_filename, keepout = paths
        grid = MapFile.read(self._resolve(yaml_filename), limits).decode()
        mask = None
        if keepout.strip():
            try:
                mask = MapFile.read(keepout, limits).decode()
            except MapLoadError as exc:
                raise MapLoadError(f'keepout mask: {exc}') from exc
        return grid, mask

    def _request_load(self):
        """Decode the files named by the parameters on the loader thread, then apply them."""
        self._load_generation += 1
        self._loader.submit(self._load, self._load_generation, self._file_params())

    def _load(self, generation, paths):
        t0 = time.perf_counter()
        try:
            result = self._decode(paths)
        except Exception as exc:  # a failed load must never kill the node nor go unheard
            result = exc
        self.get_logger().debug(f'decoded {paths} in {time.perf_counter() - t0:.2f} s')
        with self._lock:
            self._load_done = (generation, paths, result)
        self._loaded_guard.trigger()  # hand the result to the executor thread

    def _on_load_done(self):
        with self._lock:
            done, self._load_done = self._load_done, None
        if done is None:
            return
        generation, paths, result = done
        if generation != self._load_generation:
            return  # a newer request is being decoded
        if isinstance(result, Exception):
            self._revert(paths, result)
            return
        self._apply_maps(paths, result)
        self._schedule_roadmap()

    def _revert(self, paths, exc):
        """A file passed the check but failed to decode: keep serving the old maps."""
        self.get_logger().error(
            f'cannot load yaml_filename={paths[0]!r} keepout_filename={paths[1]!r}: {exc}; '
            f'still serving {self._serving("yaml_filename")} and '
            f'{self._serving("keepout_filename")}')
        served = self.served or ('', '')
        self._reverting = True
        try:
            results = self.set_parameters([
                Parameter('yaml_filename', value=served[0]),
                Parameter('keepout_filename', value=served[1])])
        finally:
            self._reverting = False
        if not all(r.successful for r in results):
            self.get_logger().warning('the parameters could not be reset to the served maps: '
                                      + '; '.join(r.reason for r in results if r.reason))

    def _apply_maps(self, paths, grids):
        self.grid, self.keepout = grids
        self.served = paths
        self._publish_maps()

    def _publish_maps(self):
        frame = self.params['frame_id']
        stamp = self.get_clock().now().to_msg()
        grid = self.grid
        self.map_pub.publish(grid_to_msg(grid, frame, stamp))
        counts = [int(np.count_nonzero(grid.data == v)) for v in (0, 100, -1)]
        self.get_logger().info(
            f'published map {self._resolve(self.served[0])}: '
            f'{grid.width} x {grid.height} cells at {grid.resolution} m, origin '
            f'{grid.origin[:2]}, free/occupied/unknown cells {counts}')
        if self.keepout is not None:
            self.keepout_pub.publish(grid_to_msg(self.keepout, frame, stamp))
            self.get_logger().info(f'published keepout mask {self.served[1]}')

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

    def _shutdown_workers(self):
        self._loader.shutdown(wait=False, cancel_futures=True)
        self._worker.shutdown(wait=False, cancel_futures=True)

    def destroy_node(self):
        self._shutdown_workers()
        return super().destroy_node()


def main(args=None):
    """Run map_node until interrupted; exit 1 when the map or a parameter is invalid."""
    spin_node(MapNode, args)


if __name__ == '__main__':
    main()
