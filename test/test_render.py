"""render: the picture's layout on a made-up run (no stack): legend, colours, crop."""

import matplotlib
import numpy as np
from conftest import DEFAULT_MAP

from mdp_planner.core.occupancy import OccupancyGrid
from mdp_planner.tools.record import RunRecord
from mdp_planner.tools.render import (MARGIN, PLAN_COLOUR, ROUTE_COLOURS, SPEED_CMAP,
                                      free_area, render)


def made_up_run():
    record = RunRecord(map=str(DEFAULT_MAP), start=[-2.0, -0.5, 0.0], goal=[1.9, 0.5, 0.0])
    record.add_path('plan', 0.0, [[-2.0, -0.5], [0.0, 0.5], [1.9, 0.5]])
    record.add_path('route', 0.0, [[-2.0, -0.5], [0.0, 0.5], [1.9, 0.5]])
    record.add_path('route', 5.0, [[-1.0, 0.0], [0.0, -1.5], [1.9, 0.5]])
    for i, s in enumerate(np.linspace(0.0, 1.0, 60)):
        record.add_pose(0.1 * i, -2.0 + 3.9 * s, -0.5 + s, 0.0, 0.2 * s)
    record.success = True
    return record


def test_legend_below_the_map_and_crop_to_the_free_area(tmp_path):
    grid = OccupancyGrid.from_yaml(str(DEFAULT_MAP))
    facts = render(made_up_run(), str(tmp_path / 'run.png'), grid)
    assert (tmp_path / 'run.png').stat().st_size > 10_000
    # Figure pixels (x0, y0, x1, y1): the legend lies wholly below the axes.
    assert facts['legend'][3] <= facts['axes'][1]
    x0, y0, x1, y1 = free_area(grid)
    assert facts['xlim'] == (x0, x1) and facts['ylim'] == (y0, y1)
    # The free area of the sandbox is a few metres wide; the image is 19.2 m.
    xmin, _, xmax, _ = grid.bounds()
    assert x1 - x0 < 0.5 * (xmax - xmin)
    rows, cols = np.nonzero(grid.data == 0)
    free_xy = grid.cell_to_world(np.stack([cols, rows], axis=1))
    assert free_xy[:, 0].min() - x0 >= MARGIN - grid.resolution


def test_route_colours_are_off_the_speed_colour_map():
    cmap = matplotlib.colormaps[SPEED_CMAP]
    ramp = cmap(np.linspace(0.0, 1.0, 256))[:, :3]
    for colour in ROUTE_COLOURS + [PLAN_COLOUR]:
        rgb = np.asarray(matplotlib.colors.to_rgb(colour))
        assert np.linalg.norm(ramp - rgb, axis=1).min() > 0.1, colour
