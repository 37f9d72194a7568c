"""Guidance beyond the NMPC horizon: shortest collision-free paths to a reach goal over discs.

The NMPC of eq. 26–30 looks N_p Δt = 3 s ahead, so a reach task whose goal lies behind a pole or
past a row end leaves the robot stalled against a hard CBF. This module gives the reach slot an
intermediate target on the shortest collision-free path, computed on an exact visibility graph.

Geometry (metres). The workspace is an axis-aligned rectangle ``bounds = (x0, y0, x1, y1)`` of
admissible robot centres (convex, so a segment between two inside points stays inside) and a set
of discs the robot centre must stay out of (pole clearance circles, a person's safe circle).

* Nodes: per disc, ``vertices`` points on a circle of radius (radius + margin) / cos(π / vertices),
  so the polygon circumscribes the inflated disc and a segment between adjacent vertices of one
  disc never enters it; nodes outside ``bounds`` or inside another inflated disc are dropped.
  Edges: node pairs whose segment keeps radius + margin (less 1e-9 m) from every disc centre.
* Goal: the disc B(c, r) of a reach predicate h(p) = r − ‖p − c‖; c may lie inside an obstacle
  ("go to my position"). A point n sees the goal if ‖n − c‖ ≤ r, or if the segment from n to
  q = c + r (n − c) / ‖n − c‖ (where the straight line n → c enters the goal disc) is clear, q is
  outside every disc's true radius and q is inside ``bounds``. Such a node has D(n) = ‖n − c‖;
  every other node D(n) = min over its edges of ‖n − m‖ + D(m) (Dijkstra from the goal). D is
  the length of a collision-free polyline from n to the entry point q, plus r.
* Query from the robot position p: segments from p are tested against the discs' true radii;
  a disc that already contains p only blocks segments heading deeper into it, so a robot pushed
  slightly into a clearance still gets a way out but is never told to drive through the disc.
  If p sees the goal, the waypoint is the task itself (c, r). Otherwise it is the visible node w
  minimising ‖p − w‖ + D(w) — the first vertex of the shortest path — with radius r − D(w).

Soundness. Every path counted in D(w) ends at c, so D(w) ≥ ‖w − c‖, and with the triangle
inequality the guided predicate h_w(p) = r − D(w) − ‖p − w‖ ≤ r − ‖p − w‖ − ‖w − c‖ ≤ r −
‖p − c‖ = h(p) for every p. Hence the guided reach CBF b_w = h_w − γ ≥ 0 implies the original
b = h − γ ≥ 0 of eq. 6 with the same γ: aiming at the waypoint never certifies a task the robot
has not met, and when the goal is in sight (direct) the two coincide. Obstacles are not enforced
here — they stay hard CBFs of the NMPC; the graph only chooses where the reach slot points.

Build a :class:`RoadMap` once per obstacle set (:func:`roadmap_for` caches them) and query it every
control step; per-goal distance fields are cached inside the map.
"""

from __future__ import annotations

import functools
import itertools
import math
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

EPS = 1e-9  # m: a segment that touches an inflated disc tangentially counts as clear
GOAL_FIELDS = 64  # distance fields kept per RoadMap (LRU)
ROADMAPS = 16  # road maps kept by roadmap_for (LRU)
_PAIR_BLOCK = 1 << 20  # (pair, disc) entries per vectorised block while building edges
# where the groups of discs a segment is tested against end (_clear_in_groups): the first 2 in
# test order (the nearest a segment end: an added disc, a goal), the next 6, the next 12, the rest
_GROUP_ENDS = (2, 8, 20)


@dataclass(frozen=True)
class Disc:
    """A disc the robot centre keeps out of: a pole's clearance circle, a person's safe circle."""

    centre: tuple[float, float]  # metres
    radius: float  # clearance the robot centre keeps, metres
    name: str = ""


@dataclass(frozen=True)
class Waypoint:
    """Where this step's reach slot points, and the path behind it."""

    centre: tuple[float, float]  # metres: where this step's reach CBF slot is centred
    radius: float  # metres: effective radius r − D(w); may be negative
    distance: float  # metres: D(p), path length from p to the goal centre; ≥ ‖p − c‖
    direct: bool  # goal disc in sight from p: centre == goal centre, radius == r
    path: tuple[tuple[float, float], ...]  # polyline p → … → goal centre, for display

    def along(self, s: np.ndarray | float) -> np.ndarray:
        """Points (n, 2) of ``path`` at arc lengths ``s`` (m) from p, clipped to its ends. On the
        path D(P(s)) = D(p) − s, so a reach slot centred on P(s) with radius r − D(p) + s is as
        sound as the waypoint's (the carrot of ``planner.agent``)."""
        pts = np.asarray(self.path, dtype=float)
        seg = np.hypot(*np.diff(pts, axis=0).T)
        cum = np.concatenate([[0.0], np.cumsum(seg)])
        s = np.clip(np.atleast_1d(np.asarray(s, dtype=float)), 0.0, cum[-1])
        return np.stack([np.interp(s, cum, pts[:, 0]), np.interp(s, cum, pts[:, 1])], axis=-1)


@dataclass(frozen=True)
class _GoalField:
    """D over the nodes that reach one goal (rounded to 1 mm), and each node's next hop."""

    centre: tuple[float, float]
    radius: float
    index: np.ndarray  # (m,) indices into RoadMap.nodes of the nodes with finite D
    nodes: np.ndarray  # (m, 2) their positions
    x: np.ndarray  # (m,) their x, contiguous
    y: np.ndarray  # (m,) their y, contiguous
    dist: np.ndarray  # (m,) their D, metres
    next_hop: np.ndarray  # (M,) next node toward the goal, −1 where the node sees the goal


_VISIBLE_CHUNK = 16  # nodes whose segments from p are tested first (RoadMap._best_visible)


def _key(x: float) -> float:
    """A length rounded to 1 mm, as a cache key."""
    return round(float(x), 3) + 0.0  # + 0.0 folds −0.0 into 0.0


class RoadMap:
    """Visibility graph over disc obstacles in a rectangle; built once, queried every step.

    ``margin`` (m) inflates the discs for the graph's own nodes and edges, so paths between
    nodes keep that much extra clearance; ``vertices`` is the polygon size per disc (the polygon
    path is at most 1/cos(π / vertices) − 1 longer than the smooth one: 2 % for 16).
    ``base``: the map of a subset of these discs with the same bounds, margin and polygon,
    whose edges are reused (:meth:`_build_edges_from`); any other map is ignored.
    """

    def __init__(
        self,
        bounds: Sequence[float],
        discs: Sequence[Disc],
        *,
        margin: float = 0.02,
        vertices: int = 16,
        base: RoadMap | None = None,
    ) -> None:
        x0, y0, x1, y1 = (float(v) for v in bounds)
        if not (x0 < x1 and y0 < y1):
            raise ValueError(f"bounds must be (x0, y0, x1, y1) with x0 < x1, y0 < y1: {bounds}")
        if vertices < 3:
            raise ValueError(f"vertices must be at least 3, got {vertices}")
        if margin < 0.0:
            raise ValueError(f"margin must be non-negative, got {margin}")
        for d in discs:
            if not d.radius >= 0.0:
                raise ValueError(f"disc radius must be non-negative: {d}")
        self.bounds = (x0, y0, x1, y1)
        self.discs = tuple(discs)
        self.margin = float(margin)
        self.vertices = int(vertices)
        self._lo = np.array([x0, y0])
        self._hi = np.array([x1, y1])
        self._centres = np.array([d.centre for d in self.discs], dtype=float).reshape(-1, 2)
        self._cx = np.ascontiguousarray(self._centres[:, 0])
        self._cy = np.ascontiguousarray(self._centres[:, 1])
        self._radii = np.array([d.radius for d in self.discs], dtype=float)
        self._r2 = self._radii**2
        self._thr2 = np.maximum(self._radii - EPS, 0.0) ** 2  # true radius, tangency allowed
        self._thr2_inflated = np.maximum(self._radii + self.margin - EPS, 0.0) ** 2
        # each disc as (x, y, radius): what identifies it to a map built on this one
        self._disc_keys = tuple((*d.centre, d.radius) for d in self.discs)
        self.nodes, self._origin = self._build_nodes()
        self.nodes.flags.writeable = False
        usable = base is not None and self._extends(base)
        self._weights = self._build_edges_from(base) if usable else self._build_edges()
        self._goals: OrderedDict[tuple[float, float, float], _GoalField] = OrderedDict()

    # -- construction ---------------------------------------------------------------------------

    def _build_nodes(self) -> tuple[np.ndarray, list[tuple[tuple[float, float, float], int]]]:
        """The graph's nodes, and where each comes from: (its disc's centre and radius, vertex)."""
        if not self.discs:
            return np.zeros((0, 2)), []
        ang = 2.0 * math.pi * np.arange(self.vertices) / self.vertices
        ring = np.stack([np.cos(ang), np.sin(ang)], axis=1)  # (V, 2)
        rho = (self._radii + self.margin) / math.cos(math.pi / self.vertices)  # (K,)
        nodes = (self._centres[:, None, :] + rho[:, None, None] * ring[None]).reshape(-1, 2)
        inside = np.all((nodes >= self._lo - EPS) & (nodes <= self._hi + EPS), axis=1)
        diff = nodes[:, None, :] - self._centres[None, :, :]
        free = np.all(np.einsum("mki,mki->mk", diff, diff) >= self._thr2_inflated, axis=1)
        kept = np.flatnonzero(inside & free)
        keys = self._disc_keys
        origin = [(keys[n // self.vertices], n % self.vertices) for n in kept.tolist()]
        return np.ascontiguousarray(nodes[kept]), origin

    def _build_edges(self) -> np.ndarray:
        """Dense (M, M) edge lengths, inf where two nodes do not see each other."""
        m = len(self.nodes)
        w = np.full((m, m), np.inf)
        if m < 2:
            return w
        i, j = np.triu_indices(m, 1)
        self._connect(w, i, j, self._centres, self._thr2_inflated)
        return w

    def _connect(
        self,
        w: np.ndarray,
        i: np.ndarray,
        j: np.ndarray,
        centres: np.ndarray,
        thr2: np.ndarray,
        order: np.ndarray | None = None,
    ) -> None:
        """Set the edge lengths of the node pairs (i, j) whose segment clears ``centres``, the
        discs tested group by group in ``order`` (default: as given; :func:`_clear_in_groups`)."""
        if order is None:
            order = np.arange(len(centres))
        block = max(1, _PAIR_BLOCK // max(1, len(centres)))
        for s in range(0, i.size, block):
            ii, jj = i[s : s + block], j[s : s + block]
            ok = _clear_in_groups(self.nodes[ii], self.nodes[jj], centres, thr2, order)
            ii, jj = ii[ok], jj[ok]
            length = np.hypot(*(self.nodes[jj] - self.nodes[ii]).T)
            w[ii, jj] = length
            w[jj, ii] = length

    @functools.cached_property
    def _edge_list(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Every edge once, (i, j, length) with i < j: what a map built on this one reuses."""
        i, j = np.nonzero(np.triu(np.isfinite(self._weights), 1))
        return i, j, self._weights[i, j]

    def _extends(self, base: RoadMap) -> bool:
        """Whether this map is ``base`` with discs added (same bounds, margin and polygon)."""
        mine, theirs = set(self._disc_keys), set(base._disc_keys)
        return (
            len(mine) == len(self.discs)  # a disc given twice: build from scratch
            and len(theirs) == len(base.discs)
            and base.bounds == self.bounds
            and base.margin == self.margin
            and base.vertices == self.vertices
            and theirs <= mine
        )

    def _build_edges_from(self, base: RoadMap) -> np.ndarray:
        """:meth:`_build_edges` for ``base`` plus a few discs (a standing person), from the
        edges of ``base``: a pair of nodes that both are nodes of ``base`` is an edge here when
        it is one there and its segment also clears the added discs; only the pairs with a new
        node are tested against every disc. Every test is the one :meth:`_build_edges` makes,
        so the matrix is the same, bit for bit, at a small part of the cost."""
        m = len(self.nodes)
        w = np.full((m, m), np.inf)
        if m < 2:
            return w
        where = {o: k for k, o in enumerate(base._origin)}
        old = np.array([where.get(o, -1) for o in self._origin], dtype=np.int64)
        here = np.full(len(base.nodes), -1, dtype=np.int64)  # base node → this map's node
        here[old[old >= 0]] = np.flatnonzero(old >= 0)
        ea, eb, length = base._edge_list
        a, b = here[ea], here[eb]
        both = (a >= 0) & (b >= 0)  # base edges whose two nodes are nodes here
        a, b, length = a[both], b[both], length[both]
        base_discs = set(base._disc_keys)
        added = np.array([k not in base_discs for k in self._disc_keys])
        if added.any():
            keep = _segments_clear(
                self.nodes[a], self.nodes[b], self._centres[added], self._thr2_inflated[added]
            )
            a, b, length = a[keep], b[keep], length[keep]
        w[a, b] = length
        w[b, a] = length
        new = np.flatnonzero(old < 0)
        if new.size:
            i, j = np.meshgrid(new, np.arange(m), indexing="ij")
            i, j = i.ravel(), j.ravel()
            pairs = (j > i) | ~np.isin(j, new)  # each pair with a new node once
            i, j = i[pairs], j[pairs]
            # the discs next to the added ones block most segments from the added nodes
            gap = np.linalg.norm(self._centres[:, None] - self._centres[added][None], axis=-1)
            near = np.argsort(gap.min(axis=1), kind="stable")
            lo, hi = np.minimum(i, j), np.maximum(i, j)
            self._connect(w, lo, hi, self._centres, self._thr2_inflated, order=near)
        return w

    @property
    def edge_count(self) -> int:
        """Number of undirected edges of the visibility graph."""
        return int(np.isfinite(self._weights).sum()) // 2

    # -- per-goal distance fields ---------------------------------------------------------------

    def _field(self, centre: tuple[float, float], radius: float) -> _GoalField:
        key = (_key(centre[0]), _key(centre[1]), _key(radius))
        field = self._goals.get(key)
        if field is not None:
            self._goals.move_to_end(key)
            return field
        c = np.array(key[:2])
        r = key[2]
        dist_c = np.hypot(*(self.nodes - c).T) if len(self.nodes) else np.zeros(0)
        sees = self._nodes_see(c, r, dist_c)
        d0 = np.where(sees, dist_c, np.inf)
        dist, next_hop = _dijkstra(self._weights, d0)
        index = np.flatnonzero(np.isfinite(dist))
        field = _GoalField(
            centre=(key[0], key[1]),
            radius=r,
            index=index,
            nodes=self.nodes[index],
            x=np.ascontiguousarray(self.nodes[index, 0]),
            y=np.ascontiguousarray(self.nodes[index, 1]),
            dist=dist[index],
            next_hop=next_hop,
        )
        self._goals[key] = field
        if len(self._goals) > GOAL_FIELDS:
            self._goals.popitem(last=False)
        return field

    def _nodes_see(self, c: np.ndarray, r: float, dist_c: np.ndarray) -> np.ndarray:
        """Which nodes see the goal disc B(c, r), graph clearance (radius + margin)."""
        within = dist_c <= r
        out = np.flatnonzero(~within)
        if out.size == 0:
            return within
        n = self.nodes[out]
        q = c + r * (n - c) / dist_c[out, None]
        # the discs next to the goal block most segments into it: they are tested first
        order = np.argsort(np.hypot(*(self._centres - c).T), kind="stable")
        clear = _clear_in_groups(n, q, self._centres, self._thr2_inflated, order)
        ok = self._entry_ok(q) & clear
        sees = within.copy()
        sees[out] = ok
        return sees

    def _entry_ok(self, q: np.ndarray) -> np.ndarray:
        """(S,) whether entry points q (S, 2) are inside bounds and outside every true disc."""
        inside = np.all((q >= self._lo - EPS) & (q <= self._hi + EPS), axis=1)
        if not self.discs:
            return inside
        diff = q[:, None, :] - self._centres[None, :, :]
        return inside & np.all(np.einsum("ski,ski->sk", diff, diff) >= self._thr2, axis=1)

    def _entry_point_ok(self, qx: float, qy: float) -> bool:
        """Scalar :meth:`_entry_ok` for the per-step direct test."""
        x0, y0, x1, y1 = self.bounds
        if not (x0 - EPS <= qx <= x1 + EPS and y0 - EPS <= qy <= y1 + EPS):
            return False
        if not self.discs:
            return True
        gx = self._cx - qx
        gy = self._cy - qy
        return bool((gx * gx + gy * gy >= self._thr2).all())

    # -- queries --------------------------------------------------------------------------------

    def _visible(self, px: float, py: float, tx: np.ndarray, ty: np.ndarray) -> np.ndarray:
        """(S,) whether the segments from p = (px, py) to the targets (tx, ty) clear the true discs.

        A disc that contains p blocks only the segments that head deeper into it: along a
        segment whose direction points away from the centre the distance grows monotonically.
        Written component-wise: this is the per-step hot path.
        """
        if not self.discs:
            return np.ones(tx.shape, dtype=bool)
        fx = self._cx - px  # (K,)
        fy = self._cy - py
        ff = fx * fx + fy * fy
        dx = tx - px  # (S,)
        dy = ty - py
        dd = dx * dx + dy * dy
        fd = dx[:, None] * fx + dy[:, None] * fy  # (S, K): (target − p)·(centre − p)
        t = (fd / np.maximum(dd, 1e-300)[:, None]).clip(0.0, 1.0)
        clear = ff - t * (2.0 * fd - t * dd[:, None]) >= self._thr2  # ‖p + t d − centre‖²
        contains = ff < self._r2
        if contains.any():
            clear[:, contains] = fd[:, contains] <= 0.0
        return clear.all(axis=1)

    def _segment_visible(self, px: float, py: float, qx: float, qy: float) -> bool:
        """:meth:`_visible` for one segment p → q (the per-step direct test)."""
        if not self.discs:
            return True
        fx = self._cx - px
        fy = self._cy - py
        ff = fx * fx + fy * fy
        dx, dy = qx - px, qy - py
        dd = max(dx * dx + dy * dy, 1e-300)
        fd = fx * dx + fy * dy
        t = (fd / dd).clip(0.0, 1.0)
        clear = ff - t * (2.0 * fd - t * dd) >= self._thr2
        return bool(np.where(ff < self._r2, fd <= 0.0, clear).all())

    def waypoint(
        self, p: Sequence[float], goal_centre: Sequence[float], goal_radius: float
    ) -> Waypoint | None:
        """Where the reach slot of the goal B(goal_centre, goal_radius) should point from p (m).

        The goal itself when it is in sight (``direct``), else the first vertex of the shortest
        path; None when no path from p reaches the goal.
        """
        px, py = float(p[0]), float(p[1])
        cx, cy = float(goal_centre[0]), float(goal_centre[1])
        r = float(goal_radius)
        if not r >= 0.0:
            raise ValueError(f"goal radius must be non-negative, got {goal_radius}")
        dist_pc = math.hypot(px - cx, py - cy)
        if dist_pc <= r:
            return Waypoint((cx, cy), r, dist_pc, True, ((px, py), (cx, cy)))
        s = r / dist_pc
        qx, qy = cx + s * (px - cx), cy + s * (py - cy)
        if self._entry_point_ok(qx, qy) and self._segment_visible(px, py, qx, qy):
            return Waypoint((cx, cy), r, dist_pc, True, ((px, py), (cx, cy)))
        field = self._field((cx, cy), r)
        if field.index.size == 0:
            return None
        through = np.hypot(field.x - px, field.y - py) + field.dist
        k = self._best_visible(px, py, field, through)
        if k < 0:
            return None
        # the field was built for the goal rounded to 1 mm: lengthen D by the rounding offset so
        # that D(w) ≥ ‖w − c‖ holds for the exact centre as well
        offset = math.hypot(cx - field.centre[0], cy - field.centre[1])
        d_w = float(field.dist[k]) + offset
        w = (float(field.nodes[k, 0]), float(field.nodes[k, 1]))
        path = [(px, py), w]
        hop = int(field.next_hop[field.index[k]])
        while hop >= 0:
            path.append((float(self.nodes[hop, 0]), float(self.nodes[hop, 1])))
            hop = int(field.next_hop[hop])
        path.append((cx, cy))
        return Waypoint(w, r - d_w, float(through[k]) + offset, False, tuple(path))

    def _best_visible(self, px: float, py: float, field: _GoalField, through: np.ndarray) -> int:
        """The field node that p sees with the smallest ``through`` (the lowest index among
        equals), −1 if p sees none: the argmin of ``through`` over the visible nodes, found by
        testing the nodes in ascending order of ``through``, a few at a time, so that the
        segments to most nodes are never tested (the nearest visible one is usually among the
        first)."""
        order = np.argsort(through, kind="stable")
        start, chunk = 0, _VISIBLE_CHUNK
        while start < order.size:
            idx = order[start : start + chunk]
            vis = self._visible(px, py, field.x[idx], field.y[idx])
            if vis.any():
                k = int(idx[int(vis.argmax())])
                return k if math.isfinite(through[k]) else -1
            start, chunk = start + chunk, 4 * chunk  # few nodes at first, then the rest quickly
        return -1

    def distance(
        self, p: Sequence[float], goal_centre: Sequence[float], goal_radius: float
    ) -> float:
        """Length (m) of the guided path from p to the goal centre; math.inf if unreachable."""
        wp = self.waypoint(p, goal_centre, goal_radius)
        return math.inf if wp is None else wp.distance

    def nodes_from(self, p: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
        """The road map's nodes that connect to p, and the path length (m) from p to each: where
        a robot at p can go, and how far it is (segments from p tested as in :meth:`waypoint`)."""
        if len(self.nodes) == 0:
            return self.nodes, np.zeros(0)
        px, py = float(p[0]), float(p[1])
        seen = self._visible(px, py, self.nodes[:, 0], self.nodes[:, 1])
        d0 = np.where(seen, np.hypot(self.nodes[:, 0] - px, self.nodes[:, 1] - py), np.inf)
        dist, _ = _dijkstra(self._weights, d0)
        keep = np.isfinite(dist)
        return self.nodes[keep], dist[keep]

    def reachable(
        self, p: Sequence[float], goal_centre: Sequence[float], goal_radius: float
    ) -> bool:
        """Whether a collision-free path from p into the goal disc exists on the graph."""
        return self.waypoint(p, goal_centre, goal_radius) is not None

    def blocked(self, p: Sequence[float]) -> bool:
        """Whether p (m) is strictly inside a disc's true radius, or outside ``bounds``."""
        pv = np.array([float(p[0]), float(p[1])])
        if np.any(pv < self._lo) or np.any(pv > self._hi):
            return True
        if not self.discs:
            return False
        diff = self._centres - pv
        return bool(np.any(np.einsum("ki,ki->k", diff, diff) < self._r2))


def _segments_clear(
    a: np.ndarray, b: np.ndarray, centres: np.ndarray, thr2: np.ndarray
) -> np.ndarray:
    """(S,) whether every segment a[s] → b[s] keeps squared distance ≥ thr2[k] from centres[k]."""
    if len(centres) == 0:
        return np.ones(len(a), dtype=bool)
    d = b - a  # (S, 2)
    f = centres[None, :, :] - a[:, None, :]  # (S, K, 2)
    dd = np.einsum("si,si->s", d, d)
    t = np.clip(np.einsum("ski,si->sk", f, d) / np.maximum(dd, 1e-300)[:, None], 0.0, 1.0)
    g = f - t[:, :, None] * d[:, None, :]
    return np.all(np.einsum("ski,ski->sk", g, g) >= thr2[None, :], axis=1)


def _clear_in_groups(
    a: np.ndarray, b: np.ndarray, centres: np.ndarray, thr2: np.ndarray, order: np.ndarray
) -> np.ndarray:
    """:func:`_segments_clear` against every disc, the discs taken in ``order`` in groups (the
    first 2, the next 6, the next 12, then the rest): each group tests only the segments that
    cleared the groups before it. The same per-disc tests, so the same answer, and with the
    discs nearest the segments' common end first, most segments are out after a few discs."""
    ok = np.ones(len(a), dtype=bool)
    if len(centres) == 0:
        return ok
    live = np.arange(len(a))
    for lo, hi in itertools.pairwise((0, *_GROUP_ENDS, len(order))):
        group = order[lo:hi]
        if group.size == 0 or live.size == 0:
            continue
        keep = _segments_clear(a[live], b[live], centres[group], thr2[group])
        ok[live[~keep]] = False
        live = live[keep]
    return ok


def _dijkstra(weights: np.ndarray, d0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Dense multi-source Dijkstra: D = min(d0, min over edges of w + D), and each next hop.

    The node settled next is the unsettled one of least D (the lowest index among equals). A
    settled node is never relaxed again without testing for it: its D is at most that of the
    node being settled, and an edge length is ≥ 0. Every array is written in place: this is the
    loop a person's new map pays once per goal (a few hundred nodes, one pass each)."""
    n = d0.size
    dist = d0.astype(float).copy()
    next_hop = np.full(n, -1, dtype=np.int64)
    todo = dist.copy()  # D of the unsettled nodes, ∞ for the settled ones
    cand = np.empty(n)
    better = np.empty(n, dtype=bool)
    for _ in range(n):
        u = int(todo.argmin())
        du = todo[u]
        if not math.isfinite(du):
            break
        todo[u] = np.inf
        np.add(weights[u], du, out=cand)
        np.less(cand, dist, out=better)
        np.copyto(dist, cand, where=better)
        np.copyto(todo, cand, where=better)
        np.copyto(next_hop, u, where=better)
    return dist, next_hop


_roadmaps: OrderedDict[tuple, RoadMap] = OrderedDict()


def roadmap_for(
    bounds: Sequence[float],
    discs: Sequence[Disc],
    *,
    margin: float = 0.02,
    vertices: int = 16,
    base: Sequence[Disc] | None = None,
) -> RoadMap:
    """The RoadMap of this obstacle set, built on first use and then reused (LRU of 16).

    ``base``: a subset of ``discs`` that stays (the static obstacles): a new map is then built
    from the cached map of ``base`` (:meth:`RoadMap._build_edges_from`, the same map at a small
    part of the cost), so a person who stops somewhere new costs milliseconds, not a rebuild.

    Bounds, centres and radii are rounded to 1 mm for the key and the map is built from the
    rounded values, so the same set always gives the same object, whatever the disc order.
    Names are not part of the key: the map keeps those of the call that built it.
    """
    rounded = sorted(
        ((_key(d.centre[0]), _key(d.centre[1]), _key(d.radius)), d.name) for d in discs
    )
    key = (
        tuple(_key(v) for v in bounds),
        tuple(g for g, _ in rounded),
        float(margin),
        int(vertices),
    )
    rm = _roadmaps.get(key)
    if rm is not None:
        _roadmaps.move_to_end(key)
        return rm
    under = None
    if base is not None and len(base) < len(discs):
        under = roadmap_for(bounds, base, margin=margin, vertices=vertices)
    rm = RoadMap(
        key[0],
        [Disc((g[0], g[1]), g[2], name) for g, name in rounded],
        margin=margin,
        vertices=vertices,
        base=under,
    )
    _roadmaps[key] = rm
    if len(_roadmaps) > ROADMAPS:
        _roadmaps.popitem(last=False)
    return rm


def roadmap_cache_clear() -> None:
    """Forget every cached RoadMap (tests, or a shell that changes arena)."""
    _roadmaps.clear()
