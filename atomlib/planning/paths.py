"""Path planning for one adatom among others: exact any-angle shortest paths, RRT, and splitting into moves.

Other adatoms are disc obstacles of a safety radius (a dimer forms below a = 0.288 nm; the hop chain zig-zags
±0.08 nm about the tip line and may side-jump by a/√3; vision and drift add a few pm).

* :func:`shortest_path` — the exact shortest path among discs: straight tangent segments and arcs of the
  obstacle circles, found by Dijkstra on the tangent graph (tangents from start and goal to every circle,
  the four bitangents of every pair, arcs between consecutive tangent points on a circle). Obstacles are added
  lazily: solve with the discs the current path hits until it hits none; a path that avoids every disc and is
  shortest among a subset of them is shortest among all (adding obstacles never shortens a path). The arcs
  are then replaced by circumscribed polygons (tangent to the circle, so still outside it) with pieces of at
  most 5°, which makes the returned polyline ≤ 0.06 % longer than the exact geodesic on the arcs.
* :func:`rrt_path` — the rapidly-exploring random tree the paper used (re-implemented, seeded).
* :func:`split_path` — cut a polyline into straight moves of at most ``max_segment_nm`` (2 nm, the range the
  agent is trained on): greedily the farthest point along the path whose chord stays clear of the obstacles.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "PLANNERS",
    "PlannedPath",
    "path_length_nm",
    "plan_path",
    "rrt_path",
    "segment_clearance_nm",
    "shortest_path",
    "split_path",
]

_ARC_PIECE_RAD = math.radians(5.0)
_EPS = 1e-9


@dataclass
class PlannedPath:
    """A collision-free path for one adatom."""

    points_nm: np.ndarray
    """``(k, 2)`` polyline from start to goal, nm (what the adatom can follow: straight pieces only)."""
    length_nm: float
    """Length of the polyline, nm."""
    geodesic_length_nm: float
    """Exact shortest length (with arcs) for the exact planner; the polyline length for RRT, nm."""
    method: str
    """``exact`` or ``rrt``."""
    n_obstacles_used: int = 0
    """Obstacles that took part in the search (the lazy exact planner) or all of them (RRT)."""
    info: dict = field(default_factory=dict)


def path_length_nm(points_nm) -> float:
    """Length of a polyline, nm."""
    p = np.asarray(points_nm, dtype=float).reshape(-1, 2)
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum()) if len(p) > 1 else 0.0


def _seg_point_dist(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Distances from points ``c`` (m, 2) to segments a→b ((s, 2) each): (s, m)."""
    ab = b - a
    L2 = np.einsum("sd,sd->s", ab, ab)
    ac = c[None, :, :] - a[:, None, :]
    t = np.einsum("smd,sd->sm", ac, ab) / np.where(L2 > 0, L2, 1.0)[:, None]
    t = np.clip(t, 0.0, 1.0)
    proj = a[:, None, :] + t[..., None] * ab[:, None, :]
    return np.linalg.norm(c[None, :, :] - proj, axis=2)


def segment_clearance_nm(a, b, centers_nm) -> np.ndarray:
    """Distance from each obstacle centre to the segment a→b, nm: ``(m,)``."""
    c = np.asarray(centers_nm, dtype=float).reshape(-1, 2)
    if len(c) == 0:
        return np.zeros(0)
    return _seg_point_dist(np.asarray(a, float)[None], np.asarray(b, float)[None], c)[0]


def _polyline_hits(points: np.ndarray, centers: np.ndarray, radii: np.ndarray, tol: float) -> np.ndarray:
    """Boolean (m,): obstacle m comes closer than radius − tol to the polyline."""
    if len(centers) == 0 or len(points) < 2:
        return np.zeros(len(centers), dtype=bool)
    d = _seg_point_dist(points[:-1], points[1:], centers).min(axis=0)
    return d < radii - tol


# -- the exact planner ---------------------------------------------------------------------------------------


def _tangent_graph_path(start: np.ndarray, goal: np.ndarray, centers: np.ndarray, radii: np.ndarray):
    """Shortest path from start to goal around the given discs (start and goal outside them).

    Returns (node list, total length) with nodes as ("p", xy) or ("c", circle index, angle), or None.
    """
    n = len(centers)
    # Node table: index → (circle or −1, angle, xy). 0 = start, 1 = goal.
    node_circle: list[int] = [-1, -1]
    node_angle: list[float] = [0.0, 0.0]
    node_xy: list[np.ndarray] = [start, goal]
    edges: list[tuple[int, int, float, float]] = []  # (u, v, length, signed arc span u→v; 0 for straight)
    seg_a: list[np.ndarray] = []
    seg_b: list[np.ndarray] = []
    seg_nodes: list[tuple[int, int, int, int]] = []  # (node u, node v, circle u, circle v)

    def add_node(ci: int, ang: float) -> int:
        node_circle.append(ci)
        node_angle.append(ang)
        node_xy.append(centers[ci] + radii[ci] * np.array([math.cos(ang), math.sin(ang)]))
        return len(node_xy) - 1

    def add_seg(u: int, v: int, cu: int, cv: int) -> None:
        seg_a.append(node_xy[u])
        seg_b.append(node_xy[v])
        seg_nodes.append((u, v, cu, cv))

    add_seg(0, 1, -1, -1)
    for pi, p in ((0, start), (1, goal)):
        for i in range(n):
            dv = p - centers[i]
            d = math.hypot(*dv)
            if d <= radii[i] + _EPS:
                continue
            base = math.atan2(dv[1], dv[0])
            beta = math.acos(min(1.0, radii[i] / d))
            for sgn in (1.0, -1.0):
                k = add_node(i, base + sgn * beta)
                add_seg(pi, k, -1, i)
    for i in range(n):
        for j in range(i + 1, n):
            dv = centers[j] - centers[i]
            d = math.hypot(*dv)
            th = math.atan2(dv[1], dv[0])
            ri, rj = radii[i], radii[j]
            if d > abs(ri - rj) + _EPS:  # outer bitangents: same normal on both circles
                g = math.acos(max(-1.0, min(1.0, (ri - rj) / d)))
                for sgn in (1.0, -1.0):
                    ang = th + sgn * g
                    add_seg(add_node(i, ang), add_node(j, ang), i, j)
            if d > ri + rj + _EPS:  # inner bitangents: opposite normals
                g = math.acos(min(1.0, (ri + rj) / d))
                for sgn in (1.0, -1.0):
                    ang = th + sgn * g
                    add_seg(add_node(i, ang), add_node(j, ang + math.pi), i, j)
    xy = np.asarray(node_xy)
    circ = np.asarray(node_circle)
    # A tangent point inside another disc is unusable.
    if n:
        dn = np.linalg.norm(xy[:, None, :] - centers[None], axis=2)
        inside = dn < radii[None] - 1e-7  # a node on circle i is on its boundary, not inside
        bad_node = inside.any(axis=1)
    else:
        bad_node = np.zeros(len(xy), dtype=bool)
    # Straight edges: free of every disc except the ones they are tangent to.
    A, B = np.asarray(seg_a), np.asarray(seg_b)
    sn = np.asarray(seg_nodes)
    if n:
        dist = _seg_point_dist(A, B, centers)  # (s, n)
        rows = np.arange(len(sn))
        for col in (2, 3):
            m = sn[:, col] >= 0
            dist[rows[m], sn[m, col]] = np.inf
        free = np.all(dist >= radii[None] - 1e-7, axis=1)
    else:
        free = np.ones(len(sn), dtype=bool)
    free &= ~bad_node[sn[:, 0]] & ~bad_node[sn[:, 1]]
    lengths = np.linalg.norm(B - A, axis=1)
    for (u, v, _, _), ok, L in zip(sn.tolist(), free.tolist(), lengths.tolist()):
        if ok:
            edges.append((u, v, L, 0.0))
    # Arcs between angularly consecutive usable tangent points of each circle, unless another disc covers
    # part of the arc (the forbidden interval of an overlapping disc j is centred on the direction to j).
    for i in range(n):
        idx = np.flatnonzero((circ == i) & ~bad_node)
        if len(idx) < 2:
            continue
        ang = np.mod(np.asarray(node_angle)[idx], 2 * math.pi)
        order = np.argsort(ang)
        idx, ang = idx[order], ang[order]
        forb = []
        for j in range(n):
            if j == i:
                continue
            dv = centers[j] - centers[i]
            d = math.hypot(*dv)
            if d >= radii[i] + radii[j] or d + radii[j] <= radii[i]:
                continue
            forb.append(math.atan2(dv[1], dv[0]) % (2 * math.pi))
        forb_arr = np.asarray(forb)
        for k in range(len(idx)):
            a0, a1 = ang[k], ang[(k + 1) % len(idx)]
            span = (a1 - a0) % (2 * math.pi)
            if len(forb_arr) and np.any(((forb_arr - a0) % (2 * math.pi)) < span):
                continue
            edges.append((int(idx[k]), int(idx[(k + 1) % len(idx)]), radii[i] * span, span))
    # Dijkstra (the graph is small after the lazy selection of obstacles).
    adj: list[list[tuple[int, float, float]]] = [[] for _ in range(len(xy))]
    for u, v, L, span in edges:
        adj[u].append((v, L, span))
        adj[v].append((u, L, -span))
    dist_to = np.full(len(xy), np.inf)
    prev = np.full(len(xy), -1)
    prev_span = np.zeros(len(xy))
    dist_to[0] = 0.0
    heap = [(0.0, 0)]
    while heap:
        du, u = heapq.heappop(heap)
        if du > dist_to[u]:
            continue
        if u == 1:
            break
        for v, L, span in adj[u]:
            nd = du + L
            if nd < dist_to[v] - 1e-12:
                dist_to[v] = nd
                prev[v] = u
                prev_span[v] = span
                heapq.heappush(heap, (nd, v))
    if not math.isfinite(dist_to[1]):
        return None
    chain = [1]
    spans = []
    while chain[-1] != 0:
        spans.append(float(prev_span[chain[-1]]))
        chain.append(int(prev[chain[-1]]))
    chain.reverse()
    spans.reverse()
    return chain, spans, float(dist_to[1]), xy, circ, np.asarray(node_angle)


def _chain_to_polyline(chain, spans, xy, circ, angles, centers, radii) -> np.ndarray:
    """Node chain → polyline; arcs become circumscribed polygons with pieces ≤ 5°."""
    pts = [xy[chain[0]]]
    for u, v, span in zip(chain[:-1], chain[1:], spans):
        if span != 0.0:
            i = circ[u]
            a0 = angles[u]
            m = max(1, math.ceil(abs(span) / _ARC_PIECE_RAD))
            h = span / (2 * m)
            r_out = radii[i] / math.cos(h)
            for k in range(m):
                t = a0 + (2 * k + 1) * h
                pts.append(centers[i] + r_out * np.array([math.cos(t), math.sin(t)]))
        pts.append(xy[v])
    out = [pts[0]]
    for p in pts[1:]:
        if np.linalg.norm(p - out[-1]) > 1e-9:
            out.append(p)
    return np.asarray(out)


def _prepare(start, goal, centers_nm, radius_nm):
    s = np.asarray(start, dtype=float).reshape(2)
    g = np.asarray(goal, dtype=float).reshape(2)
    c = np.asarray(centers_nm, dtype=float).reshape(-1, 2)
    r = np.broadcast_to(np.asarray(radius_nm, dtype=float), (len(c),)).astype(float).copy()
    if not (np.all(np.isfinite(s)) and np.all(np.isfinite(g)) and np.all(np.isfinite(c)) and np.all(r >= 0)):
        raise ValueError("start, goal, obstacle centres must be finite and radii >= 0")
    # A disc that holds the start (a neighbour already closer than the safety radius) shrinks to just exclude
    # it: the path may leave, but not get closer.
    ds = np.linalg.norm(c - s, axis=1)
    r = np.where(ds < r, 0.98 * ds, r)
    return s, g, c, r


def shortest_path(start, goal, centers_nm, radius_nm, *, max_rounds: int = 50) -> PlannedPath | None:
    """The exact shortest path from ``start`` to ``goal`` that keeps out of discs around ``centers_nm``.

    Parameters
    ----------
    start, goal : (x, y), nm.
    centers_nm : ``(m, 2)`` obstacle centres (the other adatoms), nm.
    radius_nm : safety radius, nm (scalar or one per obstacle). A disc that contains the start is shrunk to
        just exclude it.

    Returns
    -------
    PlannedPath or None
        None when the goal is inside a disc or enclosed.
    """
    s, g, c, r = _prepare(start, goal, centers_nm, radius_nm)
    if len(c) and np.any(np.linalg.norm(c - g, axis=1) < r - 1e-9):
        return None
    active = np.zeros(len(c), dtype=bool)
    poly = np.stack([s, g])
    geo = float(np.linalg.norm(g - s))
    for _ in range(max_rounds):
        hits = _polyline_hits(poly, c, r, 1e-4) & ~active
        if not hits.any():
            return PlannedPath(poly, path_length_nm(poly), geo, "exact", int(active.sum()))
        active |= hits
        # Discs that overlap an active one change where its arcs may run: include them too.
        ac = c[active]
        near = (np.linalg.norm(c[:, None] - ac[None], axis=2) < r[:, None] + r[active][None]).any(axis=1)
        active |= near
        idx = np.flatnonzero(active)
        res = _tangent_graph_path(s, g, c[idx], r[idx])
        if res is None:
            return None
        chain, spans, geo, xy, circ, angles = res
        poly = _chain_to_polyline(chain, spans, xy, circ, angles, c[idx], r[idx])
    raise RuntimeError(f"shortest_path did not converge in {max_rounds} rounds")  # pragma: no cover


# -- RRT ---------------------------------------------------------------------------------------------------


def rrt_path(start, goal, centers_nm, radius_nm, *, rng: np.random.Generator | int | None = 0,
             expand_nm: float = 0.5, goal_sample_rate: float = 0.05, max_iter: int = 3000,
             margin_nm: float = 3.0, smooth_iterations: int = 0) -> PlannedPath | None:
    """A path by a rapidly-exploring random tree (LaValle 1998), as the paper used (own implementation).

    Samples uniformly in the bounding box of start and goal enlarged by ``margin_nm`` (the goal itself with
    probability ``goal_sample_rate``), steers the nearest tree node ``expand_nm`` towards the sample, keeps the
    new edge if it clears every disc, and stops when the goal is within ``expand_nm`` of a node with a free edge.
    ``smooth_iterations`` random shortcut attempts may follow (0: the plain RRT path, as the paper's).
    Returns None when no path is found in ``max_iter`` iterations.
    """
    gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    s, g, c, r = _prepare(start, goal, centers_nm, radius_nm)
    if len(c) and np.any(np.linalg.norm(c - g, axis=1) < r - 1e-9):
        return None
    lo = np.minimum(s, g) - margin_nm
    hi = np.maximum(s, g) + margin_nm

    def free(a: np.ndarray, b: np.ndarray) -> bool:
        return not len(c) or bool(np.all(segment_clearance_nm(a, b, c) >= r))

    nodes = [s]
    parent = [-1]
    arr = np.zeros((max_iter + 2, 2))
    arr[0] = s
    found = None
    if free(s, g):
        nodes.append(g)
        parent.append(0)
        found = 1
    for _ in range(max_iter if found is None else 0):
        q = g if gen.random() < goal_sample_rate else gen.uniform(lo, hi)
        k = int(np.argmin(np.sum((arr[: len(nodes)] - q) ** 2, axis=1)))
        v = q - nodes[k]
        d = float(np.linalg.norm(v))
        if d < 1e-12:
            continue
        new = nodes[k] + v * min(1.0, expand_nm / d)
        if not free(nodes[k], new):
            continue
        nodes.append(new)
        parent.append(k)
        arr[len(nodes) - 1] = new
        if np.linalg.norm(g - new) <= expand_nm and free(new, g):
            nodes.append(g)
            parent.append(len(nodes) - 2)
            found = len(nodes) - 1
            break
    if found is None:
        return None
    chain = [found]
    while parent[chain[-1]] >= 0:
        chain.append(parent[chain[-1]])
    pts = np.asarray([nodes[i] for i in reversed(chain)])
    for _ in range(int(smooth_iterations)):
        if len(pts) < 3:
            break
        i, j = sorted(gen.choice(len(pts), 2, replace=False))
        if j - i >= 2 and free(pts[i], pts[j]):
            pts = np.concatenate([pts[: i + 1], pts[j:]])
    L = path_length_nm(pts)
    return PlannedPath(pts, L, L, "rrt", len(c), {"tree_nodes": len(nodes)})


PLANNERS: dict[str, Callable[..., PlannedPath | None]] = {"exact": shortest_path, "rrt": rrt_path}
"""The planners by name; ``exact`` is the default (never longer than RRT's paths, and deterministic)."""


def plan_path(start, goal, centers_nm, radius_nm, method: str = "exact", **kwargs) -> PlannedPath | None:
    """Plan with the named planner (``exact`` or ``rrt``)."""
    try:
        fn = PLANNERS[method]
    except KeyError:
        raise ValueError(f"unknown planner {method!r}; allowed: {sorted(PLANNERS)}") from None
    return fn(start, goal, centers_nm, radius_nm, **kwargs)


# -- splitting into moves ------------------------------------------------------------------------------------


def split_path(points_nm, max_segment_nm: float, centers_nm=(), clearance_nm: float = 0.0, *,
               step_nm: float = 0.02, reach_nm: Callable[[np.ndarray], np.ndarray] | None = None) -> np.ndarray:
    """Cut a polyline into straight moves of at most ``max_segment_nm`` that keep ``clearance_nm`` from obstacles.

    From the current point, the next waypoint is the farthest point along the polyline (sampled every
    ``step_nm``) whose chord is short enough and clears every obstacle; chords may cut the corners of the path
    where that stays clear. ``reach_nm(unit_directions)`` (``(k, 2) → (k,)``, nm) can shorten the limit per direction
    (a policy whose tip end is clipped by the action box along the axes).

    Returns
    -------
    numpy.ndarray
        ``(k + 1, 2)`` waypoints: the start, then the end of each of the k moves (the last is the goal).
    """
    p = np.asarray(points_nm, dtype=float).reshape(-1, 2)
    if len(p) < 2:
        return p.copy()
    if not (math.isfinite(max_segment_nm) and max_segment_nm > 0):
        raise ValueError(f"max_segment_nm must be > 0, got {max_segment_nm!r}")
    c = np.asarray(centers_nm, dtype=float).reshape(-1, 2)
    seg = np.diff(p, axis=0)
    seg_len = np.linalg.norm(seg, axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg_len)])
    total = float(cum[-1])
    if total < 1e-12:
        return p[[0, -1]]
    samples = np.unique(np.concatenate([np.arange(0.0, total, step_nm), cum, [total]]))

    def at(s: np.ndarray) -> np.ndarray:
        k = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(seg) - 1)
        t = (s - cum[k]) / np.where(seg_len[k] > 0, seg_len[k], 1.0)
        return p[k] + t[:, None] * seg[k]

    pts = at(samples)
    out = [p[0]]
    i = 0
    while i < len(samples) - 1:
        cand = np.arange(i + 1, len(samples))
        v = pts[cand] - pts[i]
        L = np.linalg.norm(v, axis=1)
        lim = np.full(len(cand), float(max_segment_nm))
        if reach_nm is not None:
            u = v / np.where(L > 0, L, 1.0)[:, None]
            lim = np.minimum(lim, np.asarray(reach_nm(u), dtype=float).reshape(len(u)))
        ok = L <= lim + 1e-12
        if len(c) and clearance_nm > 0 and ok.any():
            idx = np.flatnonzero(ok)
            # An obstacle already closer than the clearance (a close neighbour at the start) only forbids getting
            # closer still: its clearance shrinks to its current distance, as in the planner.
            # (0.9, not the planner's 0.98: a path that hugs such a disc from its rim leaves room for chords.)
            dist = np.linalg.norm(c - pts[i], axis=1)
            clear = np.where(dist < clearance_nm, 0.9 * dist, clearance_nm)
            d = _seg_point_dist(np.repeat(pts[i][None], len(idx), 0), pts[cand[idx]], c)
            ok[idx[np.any(d < clear[None, :], axis=1)]] = False
        if ok.any():
            j = int(cand[np.flatnonzero(ok)[-1]])
        else:
            j = i + 1  # the path itself is clear at the planning radius; take the smallest step
        out.append(pts[j])
        i = j
    out[-1] = p[-1]
    return np.asarray(out)
