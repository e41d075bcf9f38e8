"""The exact any-angle planner, RRT, and splitting paths into moves of at most 2 nm."""

import itertools
import math

import networkx as nx
import numpy as np
import pytest
from shapely.geometry import LineString, Point, Polygon
from shapely.ops import unary_union

from atomlib.planning.paths import (
    path_length_nm,
    plan_path,
    rrt_path,
    segment_clearance_nm,
    shortest_path,
    split_path,
)


def _problem(rng, n=25, r=0.6, half=5.0):
    c = rng.uniform(-half, half, (n, 2))
    s = np.array([-half - 1, rng.uniform(-3, 3)])
    g = np.array([half + 1, rng.uniform(-3, 3)])
    keep = (np.linalg.norm(c - s, axis=1) > r + 0.05) & (np.linalg.norm(c - g, axis=1) > r + 0.05)
    return s, g, c[keep]


def _clearance(points, centers):
    p = np.asarray(points)
    return min(segment_clearance_nm(a, b, centers).min() for a, b in itertools.pairwise(p))


def _polygon_reference(s, g, centers, r, n=32):
    """Shortest path among circumscribed 32-gons (a visibility graph, exact for polygons): ≥ the disc geodesic
    and within 0.33 % of it."""
    t = (np.arange(n) + 0.5) * 2 * np.pi / n
    polys = [Polygon(c + r / np.cos(np.pi / n) * np.stack([np.cos(t), np.sin(t)], 1)) for c in centers]
    union = unary_union(polys)
    inner = union.buffer(-1e-7)
    verts = [s, g] + [v for poly in polys for v in np.asarray(poly.exterior.coords)[:-1]
                      if not union.buffer(-1e-6).contains(Point(v))]
    G = nx.Graph()
    for i in range(len(verts)):
        for j in range(i + 1, len(verts)):
            seg = LineString([verts[i], verts[j]])
            if not seg.intersects(inner):
                G.add_edge(i, j, weight=seg.length)
    return nx.shortest_path_length(G, 0, 1, weight="weight")


def test_free_line_is_the_path():
    p = shortest_path((0, 0), (3, 4), np.array([[10.0, 10.0]]), 0.6)
    assert p.length_nm == pytest.approx(5.0)
    assert len(p.points_nm) == 2


@pytest.mark.parametrize("seed", range(4))
def test_exact_planner_matches_a_polygon_visibility_reference(seed):
    rng = np.random.default_rng(seed)
    s, g, c = _problem(rng, n=7, r=rng.uniform(0.4, 1.0), half=3.0)
    r = float(rng.uniform(0.4, 1.0))
    c = c[(np.linalg.norm(c - s, axis=1) > r + 0.05) & (np.linalg.norm(c - g, axis=1) > r + 0.05)]
    p = shortest_path(s, g, c, r)
    ref = _polygon_reference(s, g, c, r)
    assert p.geodesic_length_nm <= ref + 1e-6
    assert ref <= p.geodesic_length_nm * 1.0035


def test_exact_paths_clear_every_disc_and_are_never_longer_than_rrt():
    rng = np.random.default_rng(11)
    ratios, nontrivial = [], []
    for k in range(60):
        s, g, c = _problem(rng)
        p = shortest_path(s, g, c, 0.6)
        assert p is not None
        assert _clearance(p.points_nm, c) >= 0.6 - 1e-3
        assert p.geodesic_length_nm <= p.length_nm <= p.geodesic_length_nm * 1.001
        for q in (rrt_path(s, g, c, 0.6, rng=k), rrt_path(s, g, c, 0.6, rng=k, smooth_iterations=200)):
            if q is None:
                continue
            assert _clearance(q.points_nm, c) >= 0.6 - 1e-9
            ratios.append(p.length_nm / q.length_nm)
            if len(p.points_nm) > 2:
                nontrivial.append(ratios[-1])
    assert max(ratios) <= 1.0 + 1e-9
    assert len(nontrivial) > 20 and np.mean(nontrivial) < 0.95


def test_blocked_goal_enclosed_goal_and_start_inside_a_disc():
    assert shortest_path((0, 0), (2, 0), np.array([[2.1, 0.0]]), 0.6) is None  # goal inside a disc
    ring = 1.5 * np.stack([np.cos(t := np.linspace(0, 2 * np.pi, 12, endpoint=False)), np.sin(t)], 1)
    assert shortest_path((5, 0), (0, 0), ring, 0.6) is None  # discs overlap into a closed ring
    assert rrt_path((5, 0), (0, 0), ring, 0.6, rng=0, max_iter=300) is None
    # A neighbour already closer than the safety radius: the path may leave but not get closer.
    p = shortest_path((0, 0), (3, 0), np.array([[0.0, 0.4]]), 0.6)
    assert p is not None and _clearance(p.points_nm, np.array([[0.0, 0.4]])) >= 0.39 - 1e-6


def test_rrt_is_seeded_and_planners_are_selectable():
    rng = np.random.default_rng(3)
    s, g, c = _problem(rng)
    a = rrt_path(s, g, c, 0.6, rng=5)
    b = rrt_path(s, g, c, 0.6, rng=5)
    assert np.array_equal(a.points_nm, b.points_nm)
    assert plan_path(s, g, c, 0.6, "exact").method == "exact"
    with pytest.raises(ValueError, match="unknown planner"):
        plan_path(s, g, c, 0.6, "astar")


def test_split_path_moves_are_short_clear_and_as_few_as_a_straight_line_needs():
    w = split_path(np.array([[0.0, 0.0], [5.0, 0.0]]), 2.0)
    assert len(w) - 1 == 3 and np.allclose(w[-1], (5, 0))
    assert np.all(np.linalg.norm(np.diff(w, axis=0), axis=1) <= 2.0 + 1e-9)
    rng = np.random.default_rng(8)
    for _ in range(20):
        s, g, c = _problem(rng)
        p = shortest_path(s, g, c, 0.6)
        w = split_path(p.points_nm, 2.0, c, 0.55)
        steps = np.linalg.norm(np.diff(w, axis=0), axis=1)
        assert np.all(steps <= 2.0 + 1e-9)
        assert _clearance(w, c) >= 0.55 - 1e-9
        assert len(steps) >= math.ceil(path_length_nm(p.points_nm) / 2.0 - 1e-9) - 1
        assert np.allclose(w[-1], g)


def test_split_path_respects_a_direction_dependent_reach():
    # Reach 1 nm along the axes, 2 nm elsewhere: an x-axis path of 3 nm needs 3 moves.
    def reach(u):
        return np.where(np.abs(u).max(axis=1) > 0.99, 1.0, 2.0)

    w = split_path(np.array([[0.0, 0.0], [3.0, 0.0]]), 2.0, reach_nm=reach)
    assert len(w) - 1 == 3
