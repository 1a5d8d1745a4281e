"""render: draw a recorded run (``stack --record run.json`` or ``stack --bag DIR``) as a PNG.

The map cropped to its free area, the roadmap (light), the first plan, every route the
decision layer chose (colours apart from the speed colour map), the driven trajectory
coloured by speed, the blockers, the walkers, start and goal, and a legend below the map,
where it covers nothing.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from mdp_planner.core.occupancy import OccupancyGrid
from mdp_planner.tools.record import RunRecord


def _distinct_routes(record: RunRecord):
    """Routes that go somewhere new (a route shortened as the robot advances is skipped)."""
    kept = []
    for route in record.routes:
        pts = [tuple(p) for p in route['points'][1:]]
        if not pts:
            continue
        if kept:
            prev = kept[-1]
            if pts == prev[len(prev) - len(pts):]:
                continue
        kept.append(pts)
    return kept


SPEED_CMAP = 'viridis'
PLAN_COLOUR = '#1f77b4'
#: Routes: warm and pink hues, none of them on the speed colour map's blue-green-yellow.
ROUTE_COLOURS = ['#ff7f0e', '#d62728', '#e377c2', '#9467bd', '#8c564b']
BLOCKER_COLOUR = '#555555'
WALKER_COLOUR = '#c51b7d'  # magenta: apart from the routes' and the speed map's hues
MARGIN = 0.5  # [m] around the map's free area


def free_area(grid: OccupancyGrid, margin: float = MARGIN) -> tuple:
    """Bounding box ``(xmin, ymin, xmax, ymax)`` [m] of the free cells plus ``margin`` [m].

    Clipped to the map; the whole map when nothing is free.
    """
    xmin, ymin, xmax, ymax = grid.bounds()
    rows, cols = np.nonzero(grid.data == 0)
    if len(rows) == 0:
        return xmin, ymin, xmax, ymax
    cells = np.array([[cols.min(), rows.min()], [cols.max() + 1, rows.min()],
                      [cols.min(), rows.max() + 1], [cols.max() + 1, rows.max() + 1]]) - 0.5
    corners = grid.cell_to_world(cells)
    lo, hi = corners.min(axis=0) - margin, corners.max(axis=0) + margin
    return max(lo[0], xmin), max(lo[1], ymin), min(hi[0], xmax), min(hi[1], ymax)


def load(path: str):
    """``(RunRecord, grid or None)`` from a JSON record or a bag (folder or .mcap file)."""
    if Path(path).is_dir() or path.endswith('.mcap'):
        from mdp_planner.tools.bag import read_bag
        return read_bag(str(Path(path).parent if path.endswith('.mcap') else path))
    return RunRecord.load(path), None


def _speed_handle():
    """A legend entry drawn in the speed colours, as the driven line is."""
    from matplotlib.collections import LineCollection
    from matplotlib.legend_handler import HandlerLineCollection

    class Handler(HandlerLineCollection):
        def create_artists(self, legend, orig_handle, xdescent, ydescent, width, height,
                           fontsize, trans):
            x = np.linspace(-xdescent, width - xdescent, 9)
            y = np.full_like(x, height / 2 - ydescent)
            pts = np.stack([x, y], axis=1)
            lc = LineCollection(np.stack([pts[:-1], pts[1:]], axis=1), cmap=SPEED_CMAP,
                                transform=trans, linewidths=3.0)
            lc.set_array(np.linspace(0.0, 1.0, len(x) - 1))
            return [lc]

    handle = LineCollection([], cmap=SPEED_CMAP, linewidths=3.0)
    return handle, Handler()


def render(record: RunRecord, out_path: str, grid: OccupancyGrid = None) -> dict:
    """Write a PNG of ``record`` to ``out_path``; return the figure's layout facts.

    ``grid`` defaults to the map file the record names. The returned dict has ``xlim``,
    ``ylim`` [m] and ``legend`` / ``axes``: their boxes in figure pixels (x0, y0, x1, y1),
    so that a test can check that the legend covers no part of the map.
    """
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection
    from matplotlib.patches import Circle, Rectangle

    if grid is None:
        grid = OccupancyGrid.from_yaml(record.map)
    shade = np.full(grid.data.shape, 0.75)       # unknown: grey
    shade[grid.data == 0] = 1.0                  # free: white
    shade[grid.data >= 65] = 0.15                # occupied: near black
    xmin, ymin, xmax, ymax = grid.bounds()
    fig, ax = plt.subplots(figsize=(8, 8), dpi=110)
    ax.imshow(shade, cmap='gray', vmin=0, vmax=1, origin='lower',
              extent=(xmin, xmax, ymin, ymax), interpolation='nearest')

    if record.roadmap and record.roadmap['edges']:
        nodes = np.asarray(record.roadmap['nodes'])
        edges = np.asarray(record.roadmap['edges'])
        ax.add_collection(LineCollection(nodes[edges], colors='#9db4d6', linewidths=0.3,
                                         alpha=0.6, label='roadmap'))
    if record.plans:
        plan = np.asarray(record.plans[0]['points'])
        if len(plan):
            ax.plot(plan[:, 0], plan[:, 1], '--', color=PLAN_COLOUR, lw=2.0, label='first plan')
    routes = _distinct_routes(record)
    for i, pts in enumerate(routes):
        colour = ROUTE_COLOURS[i % len(ROUTE_COLOURS)]
        arr = np.asarray(pts)
        ax.plot(arr[:, 0], arr[:, 1], '-', color=colour, lw=1.4, alpha=0.9,
                label=f'route {i + 1}' if len(routes) <= 6 else (
                    'decision routes' if i == 0 else None))
    if len(record.trajectory) >= 2:
        traj = np.asarray(record.trajectory)
        xy = traj[:, 1:3]
        speed = traj[:, 4] if traj.shape[1] > 4 else np.zeros(len(traj))
        segs = np.stack([xy[:-1], xy[1:]], axis=1)
        lc = LineCollection(segs, cmap=SPEED_CMAP, linewidths=3.0)
        lc.set_array(speed[1:])
        ax.add_collection(lc)
        speed_handle, speed_handler = _speed_handle()
        fig.colorbar(lc, ax=ax, fraction=0.035, pad=0.02, label='speed [m/s]')
    blocker_size = record.blocker_size
    for blockers in record.blockers[-1:]:
        for i, (bx, by) in enumerate(blockers['poses']):
            ax.add_patch(Rectangle((bx - blocker_size / 2, by - blocker_size / 2),
                                   blocker_size, blocker_size, color=BLOCKER_COLOUR, alpha=0.85,
                                   label='blocker' if i == 0 else None))
    for i, walker in enumerate(record.walkers):
        # The segment it paces, where it walked (sim time), and its last pose.
        x0, y0, x1, y1 = walker['segment']
        ax.plot([x0, x1], [y0, y1], ':', color=WALKER_COLOUR, lw=1.2,
                label='walker segment' if i == 0 else None)
        traj = np.asarray(walker['trajectory']).reshape(-1, 3)
        if len(traj):
            ax.plot(traj[:, 1], traj[:, 2], '-', color=WALKER_COLOUR, lw=3.0, alpha=0.35,
                    label='walker trajectory' if i == 0 else None)
            ax.add_patch(Circle(traj[-1, 1:], record.walker_radius, color=WALKER_COLOUR,
                                alpha=0.6, label='walker (last pose)' if i == 0 else None))
    ax.plot(*record.start[:2], 'o', color='#2ca02c', ms=11, mec='k', label='start')
    ax.plot(*record.goal[:2], '*', color='#ffbf00', ms=18, mec='k', label='goal')

    # The map's free area (plus a margin), not the whole image, which is mostly unknown
    # space on real maps; start and goal stay in view even if they lie outside it.
    x0, y0, x1, y1 = free_area(grid)
    ends = np.asarray([record.start[:2], record.goal[:2]], dtype=float)
    lo = np.minimum([x0, y0], ends.min(axis=0) - MARGIN)
    hi = np.maximum([x1, y1], ends.max(axis=0) + MARGIN)
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    s = record.summary()
    ax.set_title(f"{'arrived' if record.success else 'did not arrive'}: plan "
                 f"{s['plan length [m]']} m, driven {s['driven length [m]']} m, "
                 f"{s['route changes']} route change(s), {s['collisions']} collisions, "
                 f"{s['drive time [s]'] or s['sim time [s]']} s sim", fontsize=10)
    ax.set_xlabel('x [m] (map frame)')
    ax.set_ylabel('y [m]')
    ax.set_aspect('equal')
    handles, labels = ax.get_legend_handles_labels()
    handler_map = {}
    if len(record.trajectory) >= 2:
        handles.append(speed_handle)
        labels.append('driven (colour: speed)')
        handler_map[speed_handle] = speed_handler
    # Below the axes: a legend inside them covered the goal or the path on some runs.
    legend = ax.legend(handles, labels, handler_map=handler_map, loc='upper center',
                       bbox_to_anchor=(0.5, -0.09), ncol=4, fontsize=8, frameon=False)
    fig.tight_layout()
    fig.savefig(out_path)
    renderer = fig.canvas.get_renderer()
    facts = {'xlim': ax.get_xlim(), 'ylim': ax.get_ylim(),
             'legend': tuple(legend.get_window_extent(renderer).extents),
             'axes': tuple(ax.get_window_extent(renderer).extents)}
    plt.close(fig)
    return facts


def main(argv=None):
    """Entry point of the ``render`` executable."""
    p = argparse.ArgumentParser(prog='render', description=__doc__.split('\n\n')[0])
    p.add_argument('record', help='run record JSON (stack --record) or bag (stack --bag)')
    p.add_argument('-o', '--output', default='run.png', help='PNG to write')
    args = p.parse_args(argv)
    record, grid = load(args.record)
    render(record, args.output, grid)
    print(f'wrote {args.output}')


if __name__ == '__main__':
    main()
