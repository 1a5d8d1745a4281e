"""Grid mode against the MovingAI benchmark's optimal octile lengths (Sturtevant 2012)."""

import numpy as np
import pytest

from conftest import MOVINGAI
from mdp_planner.core.search import astar, dijkstra, grid_graph

PASSABLE = ('.', 'G', 'S')
SHORT = 800.0      # [cells] scenario length splitting the maze sample
MAZE_SHORT = 1000  # scenarios shorter than SHORT
MAZE_LONG = 40     # and longer


def load_map(path):
    """MovingAI .map -> free mask (rows from the top of the file, as the scenarios count)."""
    lines = path.read_text().splitlines()
    assert lines[0].startswith('type octile')
    height = int(lines[1].split()[1])
    width = int(lines[2].split()[1])
    assert lines[3].strip() == 'map'
    rows = [list(r[:width]) for r in lines[4:4 + height]]
    return np.isin(np.array(rows), PASSABLE)


def load_scenarios(path):
    """(start col, start row, goal col, goal row) int array and optimal lengths."""
    rows = [line.split('\t') for line in path.read_text().splitlines()[1:] if line.strip()]
    ends = np.array([[int(r[4]), int(r[5]), int(r[6]), int(r[7])] for r in rows])
    return ends, np.array([float(r[8]) for r in rows])


def nodes(g, ends):
    s = g.node_of(ends[:, 0:2])
    t = g.node_of(ends[:, 2:4])
    assert np.all(s >= 0) and np.all(t >= 0)  # every scenario end is passable
    return s, t


def test_arena_every_scenario():
    free = load_map(MOVINGAI / 'arena.map')
    ends, optimal = load_scenarios(MOVINGAI / 'arena.map.scen')
    assert len(optimal) == 160
    g = grid_graph(free)
    s, t = nodes(g, ends)
    for fn in (dijkstra, astar):
        got = np.array([fn(g, int(a), int(b)).cost for a, b in zip(s, t)])
        assert np.max(np.abs(got - optimal)) < 1e-4


def test_maze_sample():
    """1,040 of maze512-32-9's 8,010 scenarios: a seeded sample of 1,000 of those shorter
    than 800 and 40 of the longer ones (up to 3,200).

    The maze is 97% passable and winding, so a search settles every cell within the
    optimal length: a long scenario costs a whole 254k-cell Dijkstra, hence the short
    bias that keeps the test fast. Each scenario runs one compiled Dijkstra cut just past
    its length (the cut only bounds the work: a shorter path would still be found, a
    longer one would read inf). A slice also runs the single-pair searches themselves.
    """
    free = load_map(MOVINGAI / 'maze512-32-9.map')
    ends, optimal = load_scenarios(MOVINGAI / 'maze512-32-9.map.scen')
    assert len(optimal) > 8000
    rng = np.random.default_rng(0)
    short = np.flatnonzero(optimal < SHORT)
    long = np.flatnonzero(optimal >= SHORT)
    pick = np.concatenate([rng.choice(short, MAZE_SHORT, replace=False),
                           rng.choice(long, MAZE_LONG, replace=False)])
    ends, optimal = ends[pick], optimal[pick]
    g = grid_graph(free)
    s, t = nodes(g, ends)
    got = np.array([dijkstra(g, int(a), limit=L + 1e-3).dist[int(b)]
                    for a, b, L in zip(s, t, optimal)])
    assert len(got) >= 1000
    assert np.max(np.abs(got - optimal)) < 1e-4
    for fn in (dijkstra, astar):
        r = [fn(g, int(a), int(b)).cost for a, b in zip(s[:10], t[:10])]
        assert r == pytest.approx(optimal[:10], abs=1e-4)
