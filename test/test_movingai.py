"""Grid mode against the MovingAI benchmark's optimal octile lengths (Sturtevant 2012)."""

import numpy as np
import pytest

from conftest import MOVINGAI
from mdp_planner.core.grid_graph import grid_graph
from mdp_planner.core.search import astar, dijkstra, shortest_path

PASSABLE = ('.', 'G', 'S')
SHORT = 800.0      # [cells] scenario length splitting the maze sample
MAZE_SHORT = 1000  # scenarios shorter than SHORT
MAZE_LONG = 40     # and longer
MAZE_PAIRS = 200   # of those, single-pair Dijkstra searches
MAZE_PAIRS_ASTAR = 100  # and A* searches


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


@pytest.fixture(scope='module')
def maze():
    """maze512-32-9's grid graph and a seeded sample of its scenarios.

    1,040 of its 8,010 scenarios: 1,000 of those shorter than 800 and 40 of the longer
    ones (up to 3,200), as (graph, start nodes, goal nodes, optimal lengths).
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
    return g, s, t, optimal, free, ends


def test_maze_sample(maze):
    """1,040 of maze512-32-9's scenarios, each by a Dijkstra tree cut past its length.

    The maze is 97% passable and winding, so a search settles every cell within the
    optimal length: a long scenario costs a whole 254k-cell Dijkstra, hence the short
    bias that keeps the test fast. Each scenario runs one compiled Dijkstra cut just past
    its length (the cut only bounds the work: a shorter path would still be found, a
    longer one would read inf).
    """
    g, s, t, optimal, _, _ = maze
    got = np.array([dijkstra(g, int(a), limit=L + 1e-3).dist[int(b)]
                    for a, b, L in zip(s, t, optimal)])
    assert len(got) >= 1000
    assert np.max(np.abs(got - optimal)) < 1e-4


def test_maze_single_pair_searches(maze):
    """The planner's own single-pair searches (``shortest_path``, as grid mode calls it)
    on a seeded sample of the maze scenarios above: Dijkstra (the default) on
    MAZE_PAIRS, A* on the first MAZE_PAIRS_ASTAR of them (A*'s Euclidean heuristic
    guides little in a maze, so each costs about twice a bidirectional Dijkstra).
    """
    g, s, t, optimal, free, ends = maze
    sub = np.random.default_rng(1).choice(len(optimal), MAZE_PAIRS, replace=False)
    assert np.sum(optimal[sub] >= SHORT) > 0   # some long scenarios among them
    for algorithm, n in (('dijkstra', MAZE_PAIRS), ('astar', MAZE_PAIRS_ASTAR)):
        for i in sub[:n]:
            r = shortest_path(g, int(s[i]), int(t[i]), algorithm)
            assert abs(r.cost - optimal[i]) < 1e-4, (algorithm, i)
            # The path itself, checked on the map: from the scenario's start cell to its
            # goal cell, one king move at a time over free cells, no diagonal past a
            # blocked corner, its octile length the reported cost.
            col, row = np.floor(r.points).astype(int).T
            assert (col[0], row[0], col[-1], row[-1]) == tuple(ends[i]), (algorithm, i)
            dc, dr = np.diff(col), np.diff(row)
            assert np.all(np.maximum(abs(dc), abs(dr)) == 1), (algorithm, i)
            assert free[row, col].all(), (algorithm, i)
            diag = (dc != 0) & (dr != 0)
            assert free[row[:-1][diag], col[1:][diag]].all(), (algorithm, i)
            assert free[row[1:][diag], col[:-1][diag]].all(), (algorithm, i)
            length = np.where(diag, np.sqrt(2.0), 1.0).sum()
            assert length == pytest.approx(r.cost, abs=1e-6), (algorithm, i)
