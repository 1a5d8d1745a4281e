"""Edge beliefs: Beta updates, half-life relaxation, the scan-versus-edge blocking test."""

import math

import numpy as np
import pytest

from mdp_planner.core.beliefs import EdgeBeliefs, blocked_edges, check_scan, scan_points


def test_prior_and_updates():
    b = EdgeBeliefs(0.9, n_edges=3, strength=10.0, half_life=100.0)
    np.testing.assert_allclose(b.mean, 0.9)
    b.observe_blocked([1], weight=5.0, now=0.0)
    assert b.mean[1] == pytest.approx(9.0 / 15.0)
    b.observe_open([2], weight=10.0, now=0.0)
    assert b.mean[2] == pytest.approx(19.0 / 20.0)
    assert b.mean[0] == pytest.approx(0.9)
    np.testing.assert_array_equal(b.below_prior(), [False, True, False])
    np.testing.assert_array_equal(b.blocked(0.7), [1])


def test_half_life_relaxes_evidence_back_to_the_prior():
    b = EdgeBeliefs(0.9, n_edges=1, strength=10.0, half_life=60.0, now=0.0)
    b.observe_blocked([0], weight=8.0)
    b.relax(60.0)                                   # one half-life: half the evidence
    assert b.beta[0] == pytest.approx(1.0 + 4.0)
    b.relax(120.0)
    assert b.beta[0] == pytest.approx(1.0 + 2.0)
    b.relax(60.0 * 40)
    assert b.mean[0] == pytest.approx(0.9, abs=1e-9)
    assert not b.below_prior().any()
    # A clock that goes back (a restarted simulation) does not undo anything.
    b.observe_blocked([0], weight=4.0)
    b.relax(0.0)
    assert b.beta[0] == pytest.approx(5.0, abs=1e-6)


def test_evidence_is_capped():
    b = EdgeBeliefs(0.5, n_edges=1, strength=2.0, max_evidence=10.0)
    for _ in range(100):
        b.observe_blocked([0])
    assert b.beta[0] == pytest.approx(1.0 + 10.0)


def test_a_sighting_is_one_failed_approach_however_many_scans_see_it():
    b = EdgeBeliefs(0.9, n_edges=2, strength=10.0, half_life=3600.0, max_evidence=500.0,
                    sighting_half_life=1e9)  # the scans' fading has a test of its own
    # 20 consecutive scans (2 s at 10 Hz) of one blockage: one failure, not twenty.
    for k in range(20):
        new = b.see_blocked([0], weight=1.0, now=0.1 * k)
        np.testing.assert_array_equal(new, [0] if k == 0 else [])
    assert b.beta[0] == pytest.approx(1.0 + 1.0, abs=1e-3)      # (2 s of a 1 h half-life)
    assert b.rate[0] == pytest.approx(9.0 / 11.0, abs=1e-3)
    # While it is in view the scans do say it is still shut: the next try looks bad.
    assert b.current[0] == pytest.approx(20.0)
    assert b.mean[0] == pytest.approx(9.0 / 31.0, abs=1e-3)
    assert b.sighting[0] and not b.persistent[0]
    np.testing.assert_array_equal(b.sighted(), [0])
    np.testing.assert_array_equal(b.blocked(0.5), [0])
    # The robot leaves it shut: the scans are forgotten, the failure stays, and the
    # blockage counts as one that outlasts a visit.
    b.end_sighting([0])
    assert b.mean[0] == pytest.approx(b.rate[0])
    assert b.persistent[0] and not b.sighting[0] and b.current[0] == 0.0
    np.testing.assert_array_equal(b.doubted(), [True, False])
    # Back later and seen shut again: a second failure.
    for k in range(20):
        b.see_blocked([0], now=10.0 + 0.1 * k)
    assert b.beta[0] == pytest.approx(1.0 + 2.0, abs=1e-2)
    # Edge 1 never seen blocked keeps its prior.
    assert b.mean[1] == pytest.approx(0.9) and b.beta[1] == pytest.approx(1.0)


def test_a_traversal_is_one_success_and_ends_the_sighting_as_not_lasting():
    b = EdgeBeliefs(0.9, n_edges=1, strength=10.0, half_life=3600.0)
    b.see_blocked([0], now=0.0)
    b.see_blocked([0], now=0.1)
    # The blocker went away while the robot waited, and it drove through.
    b.observe_open([0], now=5.0)
    assert not b.sighting[0] and not b.persistent[0] and b.current[0] == 0.0
    assert b.alpha[0] == pytest.approx(9.0 + 1.0, abs=1e-3)
    assert b.beta[0] == pytest.approx(1.0 + 1.0, abs=1e-3)
    # A traversal with no sighting in progress leaves a lasting blockage on record.
    b.see_blocked([0], now=10.0)
    b.end_sighting([0], persisted=True)
    b.observe_open([0], now=20.0)
    assert b.persistent[0]
    # Ending a sighting that is not in progress changes nothing.
    b.end_sighting([0], persisted=False)
    assert b.persistent[0]


def test_sightings_relax_with_the_half_life_and_their_scans_are_capped():
    b = EdgeBeliefs(0.9, n_edges=1, strength=10.0, half_life=60.0, max_evidence=5.0)
    for k in range(50):
        b.see_blocked([0], weight=2.0, now=0.0)
    assert b.current[0] == pytest.approx(5.0)
    assert b.beta[0] == pytest.approx(1.0 + 2.0)
    b.end_sighting([0])
    b.relax(60.0)                                   # one half-life: half the failure
    assert b.beta[0] == pytest.approx(1.0 + 1.0)
    b.relax(60.0 * 40)
    assert b.rate[0] == pytest.approx(0.9, abs=1e-9)
    # Back at the prior, but the edge is still known for blockages that last.
    assert not b.below_prior().any() and b.doubted().all()


def test_bad_priors_are_rejected():
    with pytest.raises(ValueError):
        EdgeBeliefs(1.0, n_edges=2)
    with pytest.raises(ValueError):
        EdgeBeliefs(np.array([0.5, np.nan]))
    with pytest.raises(ValueError):
        EdgeBeliefs(0.5)


def good_scan(n=360):
    inc = 2 * math.pi / n
    return dict(ranges=np.full(n, 2.0), angle_min=0.0, angle_max=inc * (n - 1),
                angle_increment=inc, range_min=0.12, range_max=3.5)


def test_scan_checks():
    assert check_scan(**good_scan()) is None
    scan = good_scan()
    scan['ranges'][::2] = np.inf                   # no return: legal
    scan['ranges'][1] = np.nan                     # one invalid beam: legal
    assert check_scan(**scan) is None
    scan['ranges'][:] = np.inf                     # nothing in range at all (REP 117): open space
    assert check_scan(**scan) is None
    for bad, match in [(dict(ranges=np.full(360, np.nan)), 'no beam measured'),
                       (dict(ranges=np.full(360, -np.inf)), 'no beam measured'),
                       (dict(ranges=np.full(100, 2.0)), '100 ranges'),
                       (dict(ranges=[]), '0 ranges'),
                       (dict(angle_increment=0.0), 'angle_increment'),
                       (dict(angle_max=np.nan), 'non-finite'),
                       (dict(range_min=4.0), 'range limits')]:
        scan = good_scan()
        scan.update(bad)
        assert match in check_scan(**scan)


def test_scan_points_are_in_the_map_frame():
    ranges = np.array([1.0, np.inf, 2.0, 0.05, np.nan])
    pts = scan_points((1.0, 2.0, math.pi / 2), ranges, angle_min=0.0,
                      angle_increment=math.pi / 2, range_min=0.12, range_max=3.5)
    # Beam 0 looks along the robot's heading (+y), beam 2 backwards (-y).
    np.testing.assert_allclose(pts, [[1.0, 3.0], [1.0, 0.0]], atol=1e-12)


def test_obstacle_across_an_edge_blocks_it_and_a_wall_beside_it_does_not():
    nodes = np.array([[0.0, 0.0], [3.0, 0.0], [0.0, 3.0]])
    edges = np.array([[0, 1], [0, 2]])
    # A box 0.3 m wide across edge 0-1 at x = 1.5, and a wall 0.3 m beside edge 0-2.
    box = np.stack([np.full(7, 1.5), np.linspace(-0.15, 0.15, 7)], axis=1)
    wall = np.stack([np.full(20, 0.3), np.linspace(0.5, 2.5, 20)], axis=1)
    hit, count = blocked_edges(np.vstack([box, wall]), nodes, edges, distance=0.12,
                               min_hits=3)
    np.testing.assert_array_equal(hit, [0])
    assert count[0] == 5                             # |y| <= 0.1 of the 7 points
    hit, _ = blocked_edges(box, nodes, edges, distance=0.12, min_hits=6)
    assert len(hit) == 0
    # Restricting to edges near the sensor gives the same answer, faster.
    hit, _ = blocked_edges(box, nodes, edges, 0.12, 3, center=(0.5, 0.0), radius=3.5)
    np.testing.assert_array_equal(hit, [0])
    hit, _ = blocked_edges(box, nodes, edges, 0.12, 3, center=(20.0, 20.0), radius=3.5)
    assert len(hit) == 0


def test_blocking_test_scales_to_a_big_roadmap():
    rng = np.random.default_rng(3)
    nodes = rng.uniform(0, 100, (20000, 2))
    edges = np.stack([np.arange(19999), np.arange(1, 20000)], axis=1)
    pts = rng.uniform(40, 45, (360, 2))
    hit_all, _ = blocked_edges(pts, nodes, edges, 0.12, 1)
    hit_near, _ = blocked_edges(pts, nodes, edges, 0.12, 1, center=(42.5, 42.5), radius=5.0)
    np.testing.assert_array_equal(hit_all, hit_near)


def test_blocking_test_equals_the_plain_distance_count():
    # The k-d tree prefilter only skips edges that cannot be close: the hit counts are
    # those of the full (points x edges) distance matrix, edges long and short.
    from mdp_planner.core.polyline import point_segment_distance
    rng = np.random.default_rng(7)
    for trial in range(20):
        nodes = rng.uniform(0, 10, (300, 2))
        edges = np.unique(np.sort(rng.integers(0, 300, (900, 2)), axis=1), axis=0)
        edges = edges[edges[:, 0] != edges[:, 1]]
        pts = np.vstack([rng.uniform(0, 10, (20, 2)), rng.normal(5, 0.3, (60, 2))])
        d = rng.uniform(0.05, 0.5)
        hits = (point_segment_distance(pts, nodes[edges[:, 0]], nodes[edges[:, 1]])
                <= d).sum(axis=0)
        hit, count = blocked_edges(pts, nodes, edges, d, 2)
        np.testing.assert_array_equal(hit, np.flatnonzero(hits >= 2))
        np.testing.assert_array_equal(count, hits[hits >= 2])


def test_returns_on_mapped_walls_and_the_map_border_are_not_news():
    from mdp_planner.core.beliefs import MappedObstacles
    from mdp_planner.core.occupancy import OccupancyGrid
    data = np.zeros((40, 60), dtype=np.int8)          # 3 m x 2 m at 5 cm
    data[:, 30] = 100                                  # a wall at x = 1.5 m
    grid = OccupancyGrid(data, 0.05, (0.0, 0.0, 0.0))
    mapped = MappedObstacles(grid)
    pts = np.array([[1.52, 1.0],      # on the wall
                    [1.49, 1.0],      # its face, in the free cell beside it
                    [0.8, 1.0],       # open floor: a new obstacle
                    [2.0, -1e-9],     # the border (the simulator walls it off)
                    [2.0, 1e-7],      # numerically inside, still the border
                    [5.0, 1.0]])      # outside the map
    np.testing.assert_array_equal(mapped(pts), [True, True, False, True, True, True])


def test_the_scans_of_a_sighting_fade_once_nothing_shows_the_blockage():
    # The blocker went away while the robot stayed in view: no scan ends the sighting,
    # but its scans stop counting, so the next try looks as good as the rate again.
    b = EdgeBeliefs(0.9, n_edges=1, strength=10.0, half_life=3600.0, sighting_half_life=30.0)
    for k in range(20):
        b.see_blocked([0], now=0.1 * k)
    seen = b.current[0]
    assert seen > 15.0 and b.mean[0] < 0.5
    b.relax(1.9 + 30.0)
    assert b.current[0] == pytest.approx(seen / 2.0, rel=1e-6)
    b.relax(1.9 + 300.0)
    assert b.sighting[0] and b.mean[0] == pytest.approx(b.rate[0], abs=0.01)
