"""decision_node counts a blockage once per sighting, not once per scan that shows it."""

import numpy as np
import pytest
from test_decider import PLAN, blocker_scan, far_scan
from test_decision_node import start_world


@pytest.fixture
def harness(executor):
    return start_world(executor)


def test_a_second_sighting_after_leaving_counts_again(harness):
    h = harness
    node = h.decision
    h.publish_odom(0.0, 0.0, 0.0)
    assert h.spin_until(lambda: h.routes and len(h.routes[-1].poses) == len(PLAN))
    e = node.decider.edge_index(0, 1)
    beta0 = node.decider.beliefs.beta0[e]
    # 20 scans of the box across edge 0-1, at a sensor's pace: one sighting.
    for _ in range(20):
        h.publish_scan(blocker_scan())
        h.spin_until(lambda: False, timeout=0.05)
    assert h.spin_until(lambda: node.decider.beliefs.current[e] >= 10.0)
    b = node.decider.beliefs
    assert b.sighting[e] and b.beta[e] == pytest.approx(beta0 + 1.0, abs=1e-3)
    assert b.mean[e] < 0.5 < b.rate[e]
    np.testing.assert_allclose(np.delete(b.mean, e), 0.95)
    assert h.spin_until(lambda: h.status and h.status[-1]['following'] == 'roadmap')
    # Out of scan range of the edge (3.5 m + 0.12 m): the sighting ends, still shut.
    h.publish_odom(5.0, 0.0, 0.0)
    h.spin_until(lambda: False, timeout=0.2)
    h.publish_scan(far_scan())
    assert h.spin_until(lambda: not node.decider.beliefs.sighting[e])
    b = node.decider.beliefs
    assert b.persistent[e] and b.current[e] == 0.0
    assert b.beta[e] == pytest.approx(beta0 + 1.0, abs=1e-3)
    assert b.mean[e] == pytest.approx(9.5 / 11.0, abs=1e-3)
    # The route MDP now plans a failure there as lasting the visit.
    decider = node.decider
    assert h.spin_until(lambda: decider.route_mdp is not None and decider.route_mdp.persistent[e])
    assert node.decider.route_mdp.n_states > len(node.decider.roadmap.nodes)
    # Back in front of it, seen shut again: a second failed approach.
    h.publish_odom(0.0, 0.0, 0.0)
    h.spin_until(lambda: False, timeout=0.2)
    for _ in range(20):
        h.publish_scan(blocker_scan())
        h.spin_until(lambda: False, timeout=0.05)
    assert h.spin_until(lambda: node.decider.beliefs.current[e] >= 10.0)
    assert node.decider.beliefs.beta[e] == pytest.approx(beta0 + 2.0, abs=1e-3)
    assert h.spin_until(lambda: h.status and h.status[-1]['following'] == 'roadmap')
    assert [0, 1] in h.status[-1]['blocked_edges']
