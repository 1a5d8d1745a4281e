"""solver q_learning decides as value iteration does, on the roadmap the stack builds.

tb3_sandbox's roadmap as map_node builds it (~740 nodes, the demo map), doubted edges a few
hops ahead on the plan; each chosen route is timed in value iteration's MDP.
"""

import numpy as np
import pytest
from conftest import DEFAULT_MAP

from mdp_planner.core.decider import Decider, DeciderSettings
from mdp_planner.core.occupancy import OccupancyGrid
from mdp_planner.core.roadmap import auto_samples, build_prm
from mdp_planner.core.route_mdp import RouteMDP

SCAN_PERIOD = 0.1          # [s] sim_node scans at 10 Hz
SCENARIOS = 8
BELIEFS = (0.02, 0.05, 0.3, 0.6)   # open-belief given to the doubted edges


@pytest.fixture(scope='module')
def roadmap():
    grid = OccupancyGrid.from_yaml(str(DEFAULT_MAP))
    settings = DeciderSettings()
    n = auto_samples(grid, settings.robot_radius, settings.allow_unknown)
    return build_prm(grid, n_samples=n, robot_radius=settings.robot_radius, seed=0)


def scenarios(rm, count, seed=0):
    """``(start, goal, doubted (u, v) pairs on the plan, belief, lasting)``, seeded."""
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < count:
        start, goal = (int(x) for x in rng.integers(rm.n_nodes, size=2))
        route = RouteMDP(rm, goal).shortest_route(start)
        if len(route) < 6:
            continue
        first = int(rng.integers(3))
        doubted = list(zip(route[first:], route[first + 1:]))[:int(rng.integers(1, 4))]
        out.append((start, goal, doubted, float(rng.choice(BELIEFS)), len(out) % 2 == 1))
    return out


def decider(rm, start, goal, solver):
    """A decider on the plan from ``start`` to ``goal`` with the robot at ``start``."""
    d = Decider(DeciderSettings(solver=solver))
    pose = (*rm.nodes[start], 0.0)
    plan = rm.nodes[RouteMDP(rm, goal).shortest_route(start)]
    d.step(0.0, roadmap=(rm.nodes, rm.edges), plan=plan, pose=pose)
    return d, pose


def test_q_learning_routes_are_within_5_percent_of_value_iteration(roadmap):
    rm = roadmap
    for start, goal, doubted, belief, lasting in scenarios(rm, SCENARIOS):
        routes = {}
        for solver in ('value_iteration', 'q_learning'):
            d, pose = decider(rm, start, goal, solver)
            b, e = d.beliefs, [d.edge_index(u, v) for u, v in doubted]
            b.beta[e] = b.alpha[e] * (1.0 - belief) / belief
            b.persistent[e] = lasting
            status = d.step(SCAN_PERIOD, pose=pose).status
            assert status['solver'] == solver
            routes[solver] = status['route_nodes']
            if solver == 'value_iteration':
                vi_mdp = d.route_mdp
        t_vi, t_ql = (vi_mdp.route_time(routes[s]) for s in ('value_iteration', 'q_learning'))
        assert routes['q_learning'][-1] == goal
        assert t_ql <= 1.05 * t_vi, (start, goal, doubted, belief, lasting, t_ql, t_vi)


@pytest.mark.parametrize('lasting', [False, True])
def test_q_learning_leaves_a_sighted_blocker_when_value_iteration_does(roadmap, lasting):
    # The robot in front of a blocker on the next edge of its plan: each scan adds one
    # sighting's worth of evidence, as decision_node does at 10 Hz. A table that learned
    # the new values by experience alone kept the blocked edge for seconds of scans.
    rm = roadmap
    (start, goal, doubted, _, _), = scenarios(rm, 1, seed=3)
    switched = {}
    for solver in ('value_iteration', 'q_learning'):
        d, pose = decider(rm, start, goal, solver)
        e = d.edge_index(*doubted[0])
        d.beliefs.persistent[e] = lasting
        plan_route = d.step(SCAN_PERIOD, pose=pose).status['route_nodes']
        for k in range(2, 80):
            d.beliefs.see_blocked([e], 1.0, k * SCAN_PERIOD)
            status = d.step(k * SCAN_PERIOD, pose=pose).status
            if status['route_nodes'] != plan_route:
                switched[solver] = k
                break
    assert 'value_iteration' in switched, 'value iteration never left the blocked edge'
    # Lasting, the retry model misjudges the detour's alternatives; learning may take a scan.
    assert 0 <= switched.get('q_learning', 99) - switched['value_iteration'] <= lasting, switched
