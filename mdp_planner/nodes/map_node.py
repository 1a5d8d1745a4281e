"""map_node: serves the map, the keepout mask and the probabilistic roadmap (all latched).

``map``, ``keepout_mask`` (nav_msgs/OccupancyGrid) and ``roadmap``
(visualization_msgs/MarkerArray, DESIGN.md's contract) are reliable + transient_local.
``map_source`` picks where the map comes from:

- ``file`` (default): a map_server YAML, like Nav2's map_server. A map that cannot be
  loaded at start-up stops the node with the reason. At run time a new ``yaml_filename``
  / ``keepout_filename``, or a ``~/load_map`` call (nav_msgs/srv/LoadMap, map_server's
  result codes), is checked at once (YAML and image header, within limits) and decoded
  off the executor thread; a file that fails either way leaves the old map served, and
  the file parameters always name the files served.
- ``topic``: the map of another node (a SLAM node, Nav2's map_server) on ``map_topic``.
  map_node then never publishes ``map``; it validates each grid, and rebuilds the
  roadmap when the grid changes, at most once every ``min_rebuild_period``.

The roadmap is rebuilt off the executor thread after every map or roadmap change.
"""

from __future__ import annotations

import math
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Optional

import numpy as np
from nav_msgs.msg import OccupancyGrid as OccupancyGridMsg
from nav_msgs.srv import LoadMap
from rclpy.callback_groups import ReentrantCallbackGroup
from rclpy.clock import Clock, ClockType
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rclpy.task import Future
from visualization_msgs.msg import MarkerArray

from mdp_planner import package_paths
from mdp_planner.core.occupancy import (MAX_CELLS, MAX_IMAGE_BYTES, MapFile, MapLimits,
                                        MapLoadError, OccupancyGrid)
from mdp_planner.core.roadmap import (AUTO_PER_SQRT_M2, AUTO_RANGE, CONNECTIONS, SAMPLERS,
                                      RoadmapSettings, build_roadmap)
from mdp_planner.nodes.conversions import grid_to_msg, msg_to_grid, roadmap_to_markers
from mdp_planner.nodes.lifecycle import ManagedNode
from mdp_planner.nodes.parameters import Param, ParameterSet
from mdp_planner.nodes.qos import LATCHED
from mdp_planner.nodes.spin import spin_node
from mdp_planner.nodes.validation import DropLog, check_frame, check_occupancy_grid

FILE_PARAMS = ('yaml_filename', 'keepout_filename')  # a change decodes the files again
NO_REBUILD = {'max_map_cells', 'load_map_timeout', 'min_rebuild_period'}
MAP_SOURCES = ('file', 'topic')
OWN_TOPICS = ('keepout_mask', 'roadmap')  # map_topic must not be one map_node publishes
LOAD_MAP_TIMEOUT = 30.0      # [s] a 100 M-cell map (the loader's limit) decodes in ~10 s
# A SLAM map changes every 1-5 s; a roadmap build per change would keep a core busy.
MIN_REBUILD_PERIOD = 5.0     # [s]

SUCCESS = LoadMap.Response.RESULT_SUCCESS
DOES_NOT_EXIST = LoadMap.Response.RESULT_MAP_DOES_NOT_EXIST
INVALID_DATA = LoadMap.Response.RESULT_INVALID_MAP_DATA
INVALID_METADATA = LoadMap.Response.RESULT_INVALID_MAP_METADATA
UNDEFINED_FAILURE = LoadMap.Response.RESULT_UNDEFINED_FAILURE
# How core/occupancy.py words the errors of reading an image (the rest are the YAML's).
IMAGE_ERRORS = ('map image ', 'PGM ', 'ASCII PGM ', 'cannot read ', 'occupancy data ')


def load_result(exc: Exception) -> int:
    """map_server's LoadMap result code for a failed load.

    A missing YAML or image file is MAP_DOES_NOT_EXIST, an unreadable, truncated or
    oversized image INVALID_MAP_DATA, a YAML that is malformed or holds bad fields
    INVALID_MAP_METADATA, anything else UNDEFINED_FAILURE.
    """
    if not isinstance(exc, MapLoadError):
        return UNDEFINED_FAILURE
    text = str(exc)
    if ' not found: ' in text:
        return DOES_NOT_EXIST
    if text.startswith('keepout mask: ') or text.startswith(IMAGE_ERRORS):
        return INVALID_DATA
    return INVALID_METADATA if text.startswith('map ') else UNDEFINED_FAILURE


def same_grid(a: OccupancyGrid, b: OccupancyGrid) -> bool:
    """True when two grids have the same cells, resolution [m] and origin [m, rad]."""
    return (a.resolution == b.resolution and tuple(a.origin) == tuple(b.origin)
            and a.data.shape == b.data.shape and np.array_equal(a.data, b.data))


@dataclass
class _Load:
    """One decode on the loader thread: the files to serve and who waits for the outcome."""

    generation: int
    paths: tuple                      # (yaml_filename, keepout_filename)
    served: tuple                     # what was served when asked: those files are kept
    future: Optional[Future] = None   # a load_map call waiting for (result code, reason)
    cancelled: bool = False           # the caller gave up waiting: never apply it
    result: object = None             # {'map': grid, 'keepout': mask or None} or an error


class MapNode(ManagedNode):
    """Serve a map (from a map_server YAML or another node's topic) and its roadmap.

    Configure reads the map files (a file that does not load fails it, with the reason)
    and starts the roadmap build; activate publishes the map, keepout mask and roadmap.
    """

    LAZY_CLOCK = True  # sim time read when asked (ManagedNode.now)

    def __init__(self, **kwargs):
        super().__init__('map_node', **kwargs)
        self._lock = threading.Lock()
        self._steady = Clock(clock_type=ClockType.STEADY_TIME)  # sim time may stand still
        self._drops = DropLog(self.get_logger())
        self._generation = 0       # a newer build makes older results stale
        self._load_generation = 0  # a newer load request makes older results stale
        self.grid = None
        self.keepout = None
        self.served = None         # (yaml_filename, keepout_filename) of the served maps
        self.roadmap = None
        self.map_msg = None        # the map last published (file source)
        self.map_pub = None        # file source only: a topic map is another node's
        self.maps_received = 0     # topic source: distinct maps taken
        self.maps_dropped = 0      # topic source: maps rejected by check_occupancy_grid
        self.params = ParameterSet(self, self._parameter_specs(),
                                   on_change=self.when_configured(self._on_params_changed))
        self.autostart()

    def configure(self):
        """Read the map files (MapLoadError, ParameterError), start the roadmap, serve."""
        self._loads_done = []      # _Load jobs the loader finished, for the executor thread
        self._rebuild_timer = None
        self._last_rebuild = -math.inf  # [s monotonic] last roadmap build for a topic map
        self._map_pending = False  # a topic map arrived that the roadmap does not cover yet
        self._keepout_published = False
        self._roadmap_msg = None   # the newest roadmap built, published once active
        self._published_roadmap = None  # the roadmap message last published
        self.grid = self.keepout = self.served = self.roadmap = self.map_msg = None
        self._worker = ThreadPoolExecutor(max_workers=1, thread_name_prefix='roadmap')
        self._loader = ThreadPoolExecutor(max_workers=1, thread_name_prefix='map_load')
        # The file checks wait for configure (a lifecycle manager may set the files first).
        # No silent fall back to the embedded map: a file that does not load fails here.
        self.params.validate(FILE_PARAMS)
        self.keepout_pub = self.create_lifecycle_publisher(OccupancyGridMsg, 'keepout_mask',
                                                           LATCHED)
        self.roadmap_pub = self.create_lifecycle_publisher(MarkerArray, 'roadmap', LATCHED)
        if not self.from_topic:
            self.map_pub = self.create_lifecycle_publisher(OccupancyGridMsg, 'map', LATCHED)
        self._loaded_guard = self.create_guard_condition(self._on_load_done)
        self._warn_ignored_n_samples()
        paths = self._file_params()
        self._apply_maps(paths, self._decode(paths, (None, None)))
        self._schedule_roadmap()
        # A waiting load_map call must not hold the default group: the loader's guard
        # condition, the parameter services and the subscriptions run meanwhile.
        self.create_service(LoadMap, '~/load_map', self.load_map_callback,
                            callback_group=ReentrantCallbackGroup())
        if self.from_topic:
            topic = self.params['map_topic']
            self.create_subscription(OccupancyGridMsg, topic, self.map_callback, QoSProfile(
                depth=1, reliability=ReliabilityPolicy.RELIABLE,
                durability=(DurabilityPolicy.TRANSIENT_LOCAL
                            if self.params['map_subscribe_transient_local']
                            else DurabilityPolicy.VOLATILE)))
            self.get_logger().info(f'map_source is topic: waiting for a map on '
                                   f'{self.resolve_topic_name(topic)}')

    def activate(self):
        """Publish what configure loaded (and the roadmap, once built)."""
        self._publish_maps({'map', 'keepout'})
        self._publish_roadmap()

    def _publish_roadmap(self):
        # Under the lock, once per build: activate and a build finishing at that moment
        # both published the same roadmap before (a flaky duplicate in the tests).
        with self._lock:
            msg = self._roadmap_msg
            if msg is not None and self.is_active and msg is not self._published_roadmap:
                self.roadmap_pub.publish(msg)
                self._published_roadmap = msg

    def deactivate(self):
        """Forget what went out: the next activate publishes the roadmap again."""
        with self._lock:
            self._published_roadmap = None

    def cleanup(self):
        """Drop the queued loads and builds (a running build finishes unpublished)."""
        self.map_pub = None
        with self._lock:
            self._generation += 1  # a build still running is stale
        self._loader.shutdown(wait=False, cancel_futures=True)
        self._worker.shutdown(wait=False, cancel_futures=True)

    def _parameter_specs(self):
        d = RoadmapSettings()
        return [
            Param('max_map_cells', MAX_CELLS, 'Most cells a map or keepout image (or a map '
                  'message) may have; a larger one is rejected before it is decoded '
                  '(applies to the maps loaded from then on)', low=1, high=2**40),
            Param('map_source', 'file', 'Where the map comes from: file (yaml_filename, '
                  'served on map) or topic (map_topic, published by another node; map_node '
                  'then does not publish map)', choices=MAP_SOURCES, read_only=True),
            Param('map_topic', 'map', 'Topic of the map when map_source is topic',
                  check=self._check_map_topic, read_only=True),
            Param('map_subscribe_transient_local', True, 'Subscribe to map_topic as '
                  'transient_local (map_server, slam_toolbox); false for a volatile '
                  'publisher', read_only=True),
            Param('min_rebuild_period', MIN_REBUILD_PERIOD, 'Shortest time [s] between two '
                  'roadmap builds for maps from map_topic; the newest map in between is '
                  'built', low=0.0, high=3600.0),
            Param('load_map_timeout', LOAD_MAP_TIMEOUT, 'Longest a load_map call waits for '
                  'the map to be decoded [s]; then it fails and the old map stays',
                  low=0.1, high=3600.0),
            Param('yaml_filename', '', 'Nav2 map_server YAML of the map; empty = the embedded '
                  'default map (TurtleBot3 sandbox); must be empty when map_source is topic',
                  check=self._check_yaml_filename),
            Param('keepout_filename', '', 'Nav2 keepout-filter mask YAML (same format as a '
                  'map: occupied = keep out); empty = none',
                  check=lambda v: self._check_map('keepout_filename', v) if v.strip() else None),
            Param('frame_id', 'map', 'Frame of the published map and roadmap (a map from '
                  'map_topic must be in it)', check=check_frame),
            Param('robot_radius', d.robot_radius, 'Robot radius [m] the roadmap inflates '
                  'obstacles by', low=0.0, high=5.0),
            Param('allow_unknown', d.allow_unknown, 'Let the roadmap cross unknown cells'),
            Param('n_samples_by_area', d.n_samples_by_area, 'Milestone count follows the '
                  f'free area, {AUTO_PER_SQRT_M2:.0f} x sqrt(free m^2) within {AUTO_RANGE}; '
                  'false = exactly n_samples'),
            Param('n_samples', d.n_samples, 'Roadmap milestones to sample when '
                  'n_samples_by_area is false', low=1, high=1_000_000),
            Param('k_neighbors', d.k_neighbors, 'Neighbours each milestone tries to connect '
                  'to (knn)', low=1, high=100),
            Param('connection', d.connection, 'Connection rule: k nearest, or PRM* '
                  '(k = e(1 + 1/d) log n, Karaman & Frazzoli 2011)',
                  choices=CONNECTIONS),
            Param('sampler', d.sampler, 'Milestone sampler; passage, bridge and gaussian '
                  'add milestones in doors and narrow corridors', choices=SAMPLERS),
            Param('narrow_fraction', d.narrow_fraction, 'Share of milestones the narrow-passage '
                  'sampler places', low=0.0, high=1.0),
            Param('passage_width', d.passage_width, 'Free width [m] (after inflation) at or '
                  'below which space counts as a narrow passage', low=0.05, high=10.0),
            Param('use_cache', d.use_cache, 'Reuse a roadmap built before for the same map and '
                  'parameters ($XDG_CACHE_HOME or ~/.cache, then mdp_planner/roadmaps; the '
                  '64 most recent are kept: set false for a SLAM map)'),
            Param('max_edge_length', d.max_edge_length, 'Longest roadmap edge [m]',
                  low=0.01, high=1000.0),
            Param('seed', d.seed, 'Random seed of the roadmap (same seed, same roadmap)',
                  low=0, high=2**31 - 1),
        ]

    # ------------------------------------------------------------------ parameters
    def _value(self, name: str, default):
        """A parameter's value, also while declaring (the ones declared before ``name``)."""
        if hasattr(self, 'params'):
            return self.params[name]
        return self.get_parameter(name).value if self.has_parameter(name) else default

    @property
    def from_topic(self) -> bool:
        """True when the map comes from ``map_topic`` rather than a file."""
        return self._value('map_source', 'file') == 'topic'

    def _resolve(self, path: str) -> str:
        return str(package_paths.default_map()) if path.strip() == '' else path

    def _limits(self) -> MapLimits:
        cells = self._value('max_map_cells', MAX_CELLS)
        # A larger cell limit must not be undone by the file size limit (16-bit, ASCII).
        return MapLimits(max_cells=cells, max_image_bytes=max(MAX_IMAGE_BYTES, 8 * cells))

    @staticmethod
    def _check_map_topic(topic: str):
        name = topic.strip().strip('/')
        if not name:
            return 'must not be empty'
        if name.split('/')[-1] in OWN_TOPICS:
            return f'map_node publishes {name.split("/")[-1]} itself'
        return None

    def _check_yaml_filename(self, path: str):
        if self.from_topic:
            return ('must be empty while map_source is topic (the map comes from '
                    f'{self._value("map_topic", "map")})') if path.strip() else None
        return self._check_map('yaml_filename', path)

    def _check_map(self, name: str, path: str):
        """Check the YAML and image header now (ms), so a bad file is rejected with its reason.

        The raster is decoded later, off the executor thread (see :meth:`_request_load`).
        """
        if self.lifecycle_state == 'unconfigured':
            return None  # read when configuring, which fails with the reason
        try:
            MapFile.read(self._resolve(path), self._limits())
        except (MapLoadError, OSError) as exc:
            if self.configured:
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
        if self.from_topic:
            return f'the map from {self.params["map_topic"]}'
        return f'the map {self._resolve(yaml_filename)}'

    def _warn_ignored_n_samples(self, explicit=False):
        """Say so when n_samples was set (``explicit``, or not the default) but has no effect."""
        changed = explicit or self.params['n_samples'] != RoadmapSettings.n_samples
        if self.params['n_samples_by_area'] and changed:
            self.get_logger().warning(
                f'n_samples={self.params["n_samples"]} has no effect while '
                'n_samples_by_area is true')

    def _on_params_changed(self, names: set):
        if 'n_samples' in names:
            self._warn_ignored_n_samples(explicit=True)
        if names & set(FILE_PARAMS):
            if self._file_params() == self.served:
                # Back to the files served (a reset after a failed load, a load_map that
                # names its file): nothing to decode, and a pending load is stale.
                self._load_generation += 1
            else:
                self._request_load(self._file_params())
            names = names - set(FILE_PARAMS)
        if 'frame_id' in names and self.served is not None:
            self._publish_maps({'map', 'keepout'})
        if names - NO_REBUILD:
            self._schedule_roadmap()

    def _sync_file_params(self):
        """Make yaml_filename and keepout_filename name the files served.

        Runs on the executor thread outside the parameter callback (setting parameters
        from there raises ParameterModifiedInCallbackException).
        """
        wrong = [Parameter(name, value=value) for name, value in zip(FILE_PARAMS, self.served)
                 if self.params[name] != value]
        if not wrong:
            return
        results = self.set_parameters(wrong)
        if not all(r.successful for r in results):
            self.get_logger().warning(
                'the file parameters could not be set to the served maps: '
                + '; '.join(r.reason for r in results if r.reason))

    # ------------------------------------------------------------------ files
    def _file_params(self):
        return tuple(self.params[name] for name in FILE_PARAMS)

    def _decode(self, paths, served):
        """Decode the files of ``paths`` that differ from ``served``; MapLoadError if bad.

        Returns what changes: ``{'map': grid}`` and/or ``{'keepout': mask or None}``.
        """
        limits = self._limits()
        (yaml_filename, keepout), changes = paths, {}
        if not self.from_topic and yaml_filename != served[0]:
            changes['map'] = MapFile.read(self._resolve(yaml_filename), limits).decode()
        if keepout != served[1]:
            changes['keepout'] = None
            if keepout.strip():
                try:
                    changes['keepout'] = MapFile.read(keepout, limits).decode()
                except MapLoadError as exc:
                    raise MapLoadError(f'keepout mask: {exc}') from exc
        return changes

    def _request_load(self, paths, future: Optional[Future] = None, served=None) -> _Load:
        """Decode ``paths`` on the loader thread; the executor thread then applies them.

        Files also named in ``served`` (default: the served ones) are kept, not read again.
        """
        self._load_generation += 1
        job = _Load(self._load_generation, paths, served or self.served, future)
        self._loader.submit(self._load, job)
        return job

    def _load(self, job: _Load):
        t0 = time.perf_counter()
        try:
            job.result = self._decode(job.paths, job.served)
        except Exception as exc:  # a failed load must never kill the node nor go unheard
            job.result = exc
        self.get_logger().debug(f'decoded {job.paths} in {time.perf_counter() - t0:.2f} s')
        with self._lock:
            self._loads_done.append(job)
        self._loaded_guard.trigger()  # hand the result to the executor thread

    def _on_load_done(self):
        with self._lock:
            done, self._loads_done = self._loads_done, []
        for job in done:
            outcome = self._finish_load(job)
            if job.future is not None and not job.future.done():
                job.future.set_result(outcome)

    def _finish_load(self, job: _Load):
        """Apply a decoded job if it is still the newest; ``(LoadMap result, reason)``."""
        if job.generation != self._load_generation:
            return UNDEFINED_FAILURE, 'superseded by a newer map request before it was served'
        if job.cancelled:
            outcome = UNDEFINED_FAILURE, 'the caller gave up waiting'
        elif isinstance(job.result, Exception):
            outcome = load_result(job.result), str(job.result)
            if job.future is None:  # a load_map caller logs its own failure
                self.get_logger().error(
                    f'cannot load yaml_filename={job.paths[0]!r} keepout_filename='
                    f'{job.paths[1]!r}: {job.result}; still serving '
                    f'{self._serving("yaml_filename")} and {self._serving("keepout_filename")}')
        else:
            self._apply_maps(job.paths, job.result)
            self._schedule_roadmap()
            outcome = SUCCESS, ''
        self._sync_file_params()
        return outcome

    def _apply_maps(self, paths, changes):
        self.served = paths
        if 'map' in changes:
            self.grid = changes['map']
        if 'keepout' in changes:
            self.keepout = changes['keepout']
        self._publish_maps(set(changes))

    def _publish_maps(self, which):
        if not self.is_active:
            return  # activate publishes what is served then
        frame = self.params['frame_id']
        stamp = self.now().to_msg()
        if 'map' in which and self.map_pub is not None:
            grid = self.grid
            self.map_msg = grid_to_msg(grid, frame, stamp)
            self.map_pub.publish(self.map_msg)
            counts = [int(np.count_nonzero(grid.data == v)) for v in (0, 100, -1)]
            self.get_logger().info(
                f'published map {self._resolve(self.served[0])}: '
                f'{grid.width} x {grid.height} cells at {grid.resolution} m, origin '
                f'{grid.origin[:2]}, free/occupied/unknown cells {counts}')
        if 'keepout' in which and self.keepout is not None:
            self.keepout_pub.publish(grid_to_msg(self.keepout, frame, stamp))
            self._keepout_published = True
            self.get_logger().info(f'published keepout mask {self.served[1]}')
        elif 'keepout' in which:
            # An empty grid tells a latched subscriber (planner_node) there is no mask, or
            # that it is gone: planner_node holds a goal until it knows which.
            msg = OccupancyGridMsg()
            msg.header.frame_id, msg.header.stamp = frame, stamp
            self.keepout_pub.publish(msg)
            if self._keepout_published:
                self.get_logger().info('keepout mask cleared: published an empty grid')
            self._keepout_published = False

    async def load_map_callback(self, request, response):
        """nav_msgs/srv/LoadMap as map_server serves it: switch to ``map_url``, then answer.

        The file is checked here (ms) and decoded on the loader thread; this coroutine
        waits for that (at most ``load_map_timeout``) while the executor serves the rest.
        On success ``yaml_filename`` becomes ``map_url`` and the roadmap is rebuilt.
        """
        url = request.map_url
        code, reason = self._check_map_url(url)
        if code == SUCCESS:
            # Read the file even when it is the one served: it may have changed on disk.
            job = self._request_load((url, self.served[1]), Future(), (None, self.served[1]))
            code, reason = await self._wait(job)
        if code == SUCCESS:
            response.map = self.map_msg
        else:
            self.get_logger().error(f'load_map {url!r} failed (result {code}): {reason}; '
                                    f'still serving {self._serving("yaml_filename")}')
        response.result = code
        return response

    def _check_map_url(self, url: str):
        if not self.is_active:  # as Nav2's map_server
            return UNDEFINED_FAILURE, 'map_node is not active'
        if self.from_topic:
            return UNDEFINED_FAILURE, (f'map_source is topic: the map comes from '
                                       f'{self.params["map_topic"]}, not from a file')
        if not url.strip():
            return DOES_NOT_EXIST, 'empty map_url'
        try:
            MapFile.read(url, self._limits())
        except (MapLoadError, OSError) as exc:
            return load_result(exc), str(exc)
        return SUCCESS, ''

    async def _wait(self, job: _Load):
        timeout = self.params['load_map_timeout']

        def give_up():
            if not job.future.done():
                job.cancelled = True
                job.future.set_result((UNDEFINED_FAILURE, f'the map was not decoded within '
                                       f'load_map_timeout={timeout:g} s'))

        timer = self.create_timer(timeout, give_up, clock=self._steady)
        try:
            return await job.future
        finally:
            self.destroy_timer(timer)

    # ------------------------------------------------------------------ topic source
    def map_callback(self, msg):
        """A map from another node: validate it, keep it, rebuild the roadmap when due."""
        topic = self.params['map_topic']
        error = check_occupancy_grid(msg, self.params['frame_id'], self.params['max_map_cells'])
        grid = None
        if error is None:
            try:
                grid = msg_to_grid(msg)
            except (ValueError, MapLoadError) as exc:
                error = f'malformed map: {exc}'
        if error is not None:
            self.maps_dropped += 1
            self._drops.drop(topic, f'{error}; still serving {self._serving("map")}')
            return
        if self.grid is not None and same_grid(grid, self.grid):
            return  # a SLAM node republishing an unchanged map
        first = self.grid is None
        self.grid = grid
        self.maps_received += 1
        (self.get_logger().info if first else self.get_logger().debug)(
            f'map from {topic}: {grid.width} x {grid.height} cells at {grid.resolution} m, '
            f'origin {grid.origin[:2]}')
        self._map_pending = True
        self._rebuild_when_due()

    def _rebuild_when_due(self):
        """Build for the newest topic map now, or arm a timer for when the period is over."""
        if not self._map_pending or self._rebuild_timer is not None:
            return
        wait = self._last_rebuild + self.params['min_rebuild_period'] - time.monotonic()
        if wait <= 0.0:
            self._map_pending = False
            self._last_rebuild = time.monotonic()
            self._schedule_roadmap()
        else:
            self._rebuild_timer = self.create_timer(wait, self._rebuild_timer_callback,
                                                    clock=self._steady)

    def _rebuild_timer_callback(self):
        self.destroy_timer(self._rebuild_timer)
        self._rebuild_timer = None
        self._rebuild_when_due()

    # ------------------------------------------------------------------ roadmap
    def _schedule_roadmap(self):
        if self.grid is None:
            return
        with self._lock:
            self._generation += 1
            generation = self._generation
        self._worker.submit(self._build_roadmap, generation, self.grid, dict(self.params.values))

    def _stale(self, generation) -> bool:
        with self._lock:
            return generation != self._generation

    def _build_roadmap(self, generation, grid, values):
        if self._stale(generation):
            return  # queued behind a build and superseded meanwhile: skip the work
        try:
            t0 = time.perf_counter()
            roadmap = build_roadmap(grid, RoadmapSettings.from_dict(values))
            elapsed = time.perf_counter() - t0
        except Exception as exc:  # a failed build must never kill the node
            self.get_logger().error(f'roadmap build failed: {exc}')
            return
        msg = roadmap_to_markers(roadmap.nodes, roadmap.edges, values['frame_id'],
                                 self.now().to_msg())
        with self._lock:
            if generation != self._generation:
                return  # a newer map or parameter set is already being built
            # Under the lock: no newer build may slip in between.
            self.roadmap, self._roadmap_msg = roadmap, msg
        if len(roadmap.nodes) == 0:
            self.get_logger().warning('the map has no free space for the robot: '
                                      'the roadmap is empty')
        n_comp = len(np.unique(roadmap.components())) if len(roadmap.nodes) else 0
        what = f'{len(roadmap.nodes)} nodes, {len(roadmap.edges)} edges, {n_comp} components'
        active = self.is_active  # else activate publishes it
        self._publish_roadmap()
        self.get_logger().info(f'{"published" if active else "built"} roadmap: {what}, '
                               f'built in {elapsed * 1000:.0f} ms')


def main(args=None):
    """Run map_node until interrupted; exit 1 when the map or a parameter is invalid."""
    spin_node(MapNode, args)


if __name__ == '__main__':
    main()
