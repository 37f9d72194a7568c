"""Guidance beyond the horizon (planner/guidance.py): shortest collision-free paths over discs,
and the soundness of the guided reach predicate (h_w ≤ h everywhere, equality when direct).

The "tight vineyard": arena bounds (0.1, 0.1, 3.7, 4.5), a 3 × 3 grid of poles with clearance
0.4 m (gaps between clearance circles 0.2 m in x, 0.3 m in y), 12 shelves of goal radius 0.2 m.
"""

from __future__ import annotations

import itertools
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from stlfleet.planner.guidance import Disc, RoadMap, Waypoint, roadmap_cache_clear, roadmap_for

BOUNDS = (0.1, 0.1, 3.7, 4.5)
POLES = tuple(Disc((x, y), 0.4, "pole") for y in (1.2, 2.3, 3.4) for x in (0.9, 1.9, 2.9))
SHELVES = tuple((x, y) for y in (0.65, 1.75, 2.85, 3.95) for x in (0.9, 1.9, 2.9))
SHELF_R = 0.2
PERSON = Disc((3.45, 2.3), 0.35, "person")


@pytest.fixture(scope="module")
def tight() -> RoadMap:
    return RoadMap(BOUNDS, POLES)


@pytest.fixture(scope="module")
def tight_person() -> RoadMap:
    return RoadMap(BOUNDS, (*POLES, PERSON))


def h(p, centre, radius) -> float:
    return radius - math.dist(p, centre)


def seg_point_distance(a, b, c) -> float:
    a, b, c = (np.asarray(v, float) for v in (a, b, c))
    d = b - a
    t = 0.0 if not d @ d else float(np.clip((c - a) @ d / (d @ d), 0.0, 1.0))
    return float(np.linalg.norm(a + t * d - c))


def assert_path_clear(wp: Waypoint, discs, goal_centre, goal_radius) -> None:
    """Every path segment keeps the true radius of every disc, up to the goal disc's edge."""
    pts = [np.asarray(v, float) for v in wp.path]
    c = np.asarray(goal_centre, float)
    last = pts[-2]
    pts[-1] = c + goal_radius * (last - c) / np.linalg.norm(last - c)  # entry point q
    for a, b in itertools.pairwise(pts):
        for d in discs:
            if math.dist(a, d.centre) < d.radius:  # the start inside a clearance: heads out
                assert (b - a) @ (a - np.asarray(d.centre)) >= 0.0
                continue
            assert seg_point_distance(a, b, d.centre) >= d.radius - 1e-9, (a, b, d)


def crosses(a, b, c, d) -> bool:
    """Whether the segments a–b and c–d properly intersect."""

    def orient(p, q, r) -> float:
        return (q[0] - p[0]) * (r[1] - p[1]) - (q[1] - p[1]) * (r[0] - p[0])

    return orient(a, b, c) * orient(a, b, d) < 0 and orient(c, d, a) * orient(c, d, b) < 0


def analytic_around_circle(p, c, centre, radius) -> float:
    """Shortest path from p to c round a circle: two tangents and the arc between them."""
    a = math.dist(p, centre)
    b = math.dist(c, centre)
    ang = math.acos(
        np.dot(np.subtract(p, centre), np.subtract(c, centre)) / (a * b)
    )  # angle p–centre–c
    arc = ang - math.acos(radius / a) - math.acos(radius / b)
    assert arc > 0.0  # the straight line is blocked
    return math.sqrt(a * a - radius * radius) + math.sqrt(b * b - radius * radius) + radius * arc


# -- hand-computed cases -------------------------------------------------------------------------


def test_nothing_in_the_way_is_a_straight_line():
    rm = RoadMap((0.0, 0.0, 5.0, 5.0), [Disc((4.0, 4.0), 0.4)])
    wp = rm.waypoint((0.5, 0.5), (3.5, 1.5), 0.2)
    straight = math.dist((0.5, 0.5), (3.5, 1.5))
    assert wp == Waypoint((3.5, 1.5), 0.2, straight, True, ((0.5, 0.5), (3.5, 1.5)))
    assert rm.distance((0.5, 0.5), (3.5, 1.5), 0.2) == pytest.approx(math.hypot(3.0, 1.0))


def test_no_discs_at_all():
    rm = RoadMap((0.0, 0.0, 2.0, 2.0), [])
    assert len(rm.nodes) == 0
    wp = rm.waypoint((0.1, 0.1), (1.9, 1.9), 0.1)
    assert wp is not None and wp.direct
    assert rm.distance((0.1, 0.1), (1.9, 1.9), 0.1) == pytest.approx(1.8 * math.sqrt(2))


def test_inside_the_goal_is_direct():
    wp = RoadMap(BOUNDS, POLES).waypoint((0.95, 0.7), (0.9, 0.65), 0.2)
    assert wp is not None and wp.direct
    assert wp.centre == (0.9, 0.65) and wp.radius == 0.2


@pytest.mark.parametrize("vertices", [16, 32])
def test_a_pole_in_the_way_is_passed_on_its_tangent_side(vertices):
    pole = Disc((5.0, 5.0), 1.0)
    rm = RoadMap((0.0, 0.0, 10.0, 10.0), [pole], margin=0.02, vertices=vertices)
    p, c, r = (2.0, 5.2), (8.0, 5.0), 0.1
    wp = rm.waypoint(p, c, r)
    assert wp is not None and not wp.direct
    # p sits slightly above the axis, so the upper side is shorter
    assert wp.centre[1] > 5.0
    assert math.dist(wp.centre, pole.centre) == pytest.approx(1.02 / math.cos(math.pi / vertices))
    # the segment p → w is clear, and w is the polygon vertex next to the upper tangent point
    assert seg_point_distance(p, wp.centre, pole.centre) >= 1.0
    a = math.dist(p, pole.centre)
    tangent = math.atan2(p[1] - 5.0, p[0] - 5.0) - math.acos(1.02 / a)
    w_angle = math.atan2(wp.centre[1] - 5.0, wp.centre[0] - 5.0)
    assert abs(w_angle - tangent) <= 2.0 * math.pi / vertices
    # the smooth path round the inflated disc, and a lower bound no path can beat
    assert wp.distance == pytest.approx(analytic_around_circle(p, c, pole.centre, 1.02), rel=0.02)
    assert wp.distance >= analytic_around_circle(p, c, pole.centre, 1.0)
    assert wp.radius == pytest.approx(r - (wp.distance - math.dist(p, wp.centre)))
    assert wp.path[0] == p and wp.path[1] == wp.centre and wp.path[-1] == c
    assert sum(math.dist(a, b) for a, b in itertools.pairwise(wp.path)) == (
        pytest.approx(wp.distance)
    )
    assert_path_clear(wp, [pole], c, r)


def test_goal_centre_inside_a_person_is_reachable_from_outside():
    person = Disc((5.0, 5.0), 0.35, "person")
    pole = Disc((3.5, 5.0), 0.4, "pole")
    rm = RoadMap((0.0, 0.0, 10.0, 10.0), [person, pole])
    # "go to my position": goal radius 0.6 round the person's centre
    wp = rm.waypoint((7.0, 5.0), person.centre, 0.6)
    assert wp is not None and wp.direct
    # from behind the pole: guided round it, still reaches the person
    p = (2.5, 5.0)
    wp = rm.waypoint(p, person.centre, 0.6)
    assert wp is not None and not wp.direct
    assert rm.reachable(p, person.centre, 0.6)
    assert math.dist(p, person.centre) < wp.distance < math.inf
    assert_path_clear(wp, [person, pole], person.centre, 0.6)
    # a goal disc inside the person's safe circle cannot be entered
    assert rm.waypoint((7.0, 5.0), person.centre, 0.3) is None


def test_a_goal_sealed_off_by_discs_and_walls_is_unreachable():
    wall = [Disc((2.0, 0.25 + 0.5 * k), 0.3, f"wall {k}") for k in range(8)]  # y from −0.05 to 4.05
    rm = RoadMap((0.0, 0.0, 4.0, 4.0), wall)
    goal = (3.5, 2.0)
    assert rm.waypoint((0.5, 2.0), goal, 0.2) is None
    assert not rm.reachable((0.5, 2.0), goal, 0.2)
    assert rm.distance((0.5, 2.0), goal, 0.2) == math.inf
    assert rm.waypoint((0.5, 0.02), goal, 0.2) is None  # not along the wall either
    assert rm.reachable((3.0, 0.5), goal, 0.2)  # from the goal's side it is


def test_blocked():
    rm = RoadMap(BOUNDS, POLES)
    assert rm.blocked((0.9, 1.2))  # a pole's centre
    assert rm.blocked((0.9 + 0.39, 1.2))  # inside the clearance
    assert not rm.blocked((0.9 + 0.41, 1.2))
    assert not rm.blocked((0.3, 1.75))
    assert rm.blocked((0.05, 1.75)) and rm.blocked((0.3, 4.6))  # outside the bounds
    assert not rm.blocked((0.1, 0.1))  # on the bounds


def test_tight_vineyard_routes_through_a_gap(tight):
    p, c = (0.3, 1.75), (1.9, 3.95)
    wp = tight.waypoint(p, c, SHELF_R)
    assert wp is not None and not wp.direct
    assert wp.distance > math.dist(p, c)
    assert_path_clear(wp, POLES, c, SHELF_R)
    # the path slips between two neighbouring poles (the chord of their centres is crossed)
    pairs = [
        (a.centre, b.centre)
        for a in POLES
        for b in POLES
        if math.isclose(math.dist(a.centre, b.centre), 1.0)
        or math.isclose(math.dist(a.centre, b.centre), 1.1)
    ]
    legs = list(itertools.pairwise(wp.path))
    assert any(crosses(a, b, c0, c1) for a, b in legs for c0, c1 in pairs)


def test_a_standing_person_closes_the_right_lane(tight, tight_person):
    p, c = (3.45, 1.0), (3.45, 3.0)
    free = tight.waypoint(p, c, SHELF_R)
    assert free is not None and free.direct and free.distance == pytest.approx(2.0)
    wp = tight_person.waypoint(p, c, SHELF_R)
    assert wp is not None and not wp.direct
    assert wp.distance > free.distance + 0.5
    assert_path_clear(wp, (*POLES, PERSON), c, SHELF_R)
    # round through the grid: the path goes left of the pole column at x = 2.9
    assert min(x for x, _ in wp.path) < 2.9 - 0.4


def test_a_robot_slightly_inside_a_clearance_gets_a_way_out(tight):
    # 1 cm inside the clearance of pole (1.9, 2.3), on its left, goal behind the pole
    p = (1.9 - 0.39, 2.3)
    c = (2.9, 2.85)
    assert tight.blocked(p)
    wp = tight.waypoint(p, c, SHELF_R)
    assert wp is not None and not wp.direct  # not told to drive through the pole
    assert (np.subtract(wp.centre, p) @ np.subtract(p, (1.9, 2.3))) >= 0.0
    assert_path_clear(wp, POLES, c, SHELF_R)


def test_graph_nodes_keep_out_of_the_inflated_discs(tight_person):
    nodes = tight_person.nodes
    x0, y0, x1, y1 = BOUNDS
    assert np.all((nodes >= (x0, y0)) & (nodes <= (x1, y1)))
    for d in (*POLES, PERSON):
        assert np.all(np.linalg.norm(nodes - d.centre, axis=1) >= d.radius + 0.02 - 1e-9)


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError):
        RoadMap((1.0, 0.0, 0.0, 1.0), [])
    with pytest.raises(ValueError):
        RoadMap(BOUNDS, POLES, vertices=2)
    with pytest.raises(ValueError):
        RoadMap(BOUNDS, [Disc((1.0, 1.0), -0.1)])
    with pytest.raises(ValueError):
        RoadMap(BOUNDS, POLES).waypoint((0.3, 0.3), (1.0, 1.0), -0.1)


# -- soundness -----------------------------------------------------------------------------------

coord = st.tuples(st.floats(0.1, 3.7), st.floats(0.1, 4.5))


@settings(max_examples=400, deadline=None)
@given(p=coord, shelf=st.sampled_from(SHELVES), person=st.booleans())
def test_guided_reach_implies_the_original(tight, tight_person, p, shelf, person):
    rm = tight_person if person else tight
    wp = rm.waypoint(p, shelf, SHELF_R)
    if rm.blocked(p):
        if wp is None:
            return
    else:
        assert wp is not None  # every shelf can be reached from all of the free space
    assert h(p, wp.centre, wp.radius) <= h(p, shelf, SHELF_R) + 1e-12
    assert wp.distance >= math.dist(p, shelf) - 1e-12
    if wp.direct:
        assert wp.centre == shelf and wp.radius == SHELF_R
        assert h(p, wp.centre, wp.radius) == h(p, shelf, SHELF_R)
    else:
        # and for every other point, too: the waypoint's disc lies inside the goal's
        for q in ((0.1, 0.1), (3.7, 4.5), shelf, wp.centre, p):
            assert h(q, wp.centre, wp.radius) <= h(q, shelf, SHELF_R) + 1e-12


@settings(max_examples=200, deadline=None)
@given(
    p=coord,
    goal=st.tuples(st.floats(0.1, 3.7), st.floats(0.1, 4.5)),
    radius=st.floats(0.05, 0.8),
)
def test_soundness_for_goals_off_the_millimetre_grid(tight_person, p, goal, radius):
    wp = tight_person.waypoint(p, goal, radius)
    if wp is None:
        return
    assert h(p, wp.centre, wp.radius) <= h(p, goal, radius) + 1e-12
    assert h(wp.centre, wp.centre, wp.radius) <= h(wp.centre, goal, radius) + 1e-12
    if wp.direct:
        assert wp.centre == goal and wp.radius == radius


# -- caching -------------------------------------------------------------------------------------


def test_roadmap_for_reuses_the_map_of_the_same_obstacles():
    roadmap_cache_clear()
    a = roadmap_for(BOUNDS, [*POLES, PERSON])
    assert roadmap_for(BOUNDS, [*POLES, PERSON]) is a
    nudged = Disc((3.45 + 2e-4, 2.3 - 2e-4), 0.35, "person")  # within the 1 mm rounding
    assert roadmap_for(BOUNDS, [PERSON, *POLES]) is a  # order does not matter
    assert roadmap_for(BOUNDS, [*POLES, nudged]) is a
    moved = roadmap_for(BOUNDS, [*POLES, Disc((3.45, 1.8), 0.35, "person")])
    assert moved is not a
    assert roadmap_for(BOUNDS, [*POLES, PERSON], margin=0.05) is not a
    assert roadmap_for(BOUNDS, [*POLES, PERSON]) is a


@settings(max_examples=25, deadline=None)
@given(
    people=st.lists(
        st.tuples(st.floats(0.1, 3.7), st.floats(0.1, 4.5), st.floats(0.1, 0.6)),
        min_size=1,
        max_size=3,
    )
)
def test_a_map_built_from_its_static_part_is_the_map_built_from_scratch(people):
    """Standing people added to the poles' map: the same nodes and edge lengths, bit for bit,
    as building the whole map again, wherever they stand (on a pole, at a wall, on a node)."""
    extra = [Disc((round(x, 3), round(y, 3)), round(r, 3), "person") for x, y, r in people]
    discs = sorted([*POLES, *extra], key=lambda d: (d.centre, d.radius))
    base = RoadMap(BOUNDS, POLES)
    full = RoadMap(BOUNDS, discs)
    reused = RoadMap(BOUNDS, discs, base=base)
    assert np.array_equal(reused.nodes, full.nodes)
    assert np.array_equal(reused._weights, full._weights)
    for goal in SHELVES[:4]:
        start = (0.3, 0.3)
        assert reused.waypoint(start, goal, SHELF_R) == full.waypoint(start, goal, SHELF_R)


def test_a_base_map_that_does_not_fit_is_not_used():
    """A base with other bounds or margin, with a disc the map lacks, or a disc given twice:
    the map is built from scratch and is the same as without a base."""
    full = RoadMap(BOUNDS, (*POLES, PERSON))
    for base in (
        RoadMap((0.1, 0.1, 3.6, 4.5), POLES),
        RoadMap(BOUNDS, POLES, margin=0.05),
        RoadMap(BOUNDS, (*POLES, Disc((0.5, 0.5), 0.2))),
        RoadMap(BOUNDS, (*POLES, POLES[0])),
    ):
        assert not full._extends(base) or base.discs == full.discs
        assert np.array_equal(RoadMap(BOUNDS, (*POLES, PERSON), base=base)._weights, full._weights)


def test_roadmap_for_builds_a_person_map_on_the_cached_static_map():
    roadmap_cache_clear()
    static = roadmap_for(BOUNDS, POLES)
    with_person = roadmap_for(BOUNDS, [*POLES, PERSON], base=POLES)
    assert roadmap_for(BOUNDS, POLES) is static  # the base stayed cached
    assert np.array_equal(with_person._weights, RoadMap(BOUNDS, with_person.discs)._weights)
    assert roadmap_for(BOUNDS, [*POLES, PERSON]) is with_person  # the key is the discs alone


def test_roadmap_for_forgets_the_oldest_maps():
    roadmap_cache_clear()
    first = roadmap_for(BOUNDS, [Disc((1.0, 1.0), 0.3)])
    for k in range(16):
        roadmap_for(BOUNDS, [Disc((1.0, 1.5 + 0.1 * k), 0.3)])
    assert roadmap_for(BOUNDS, [Disc((1.0, 1.0), 0.3)]) is not first


def test_distance_fields_are_reused_per_goal(tight):
    tight.waypoint((0.3, 1.75), (2.9, 3.95), SHELF_R)
    field = tight._field((2.9, 3.95), SHELF_R)
    tight.waypoint((0.3, 2.85), (2.9, 3.95), SHELF_R)
    assert tight._field((2.9, 3.95), SHELF_R) is field


def test_importing_guidance_loads_no_transport_or_viewer():
    code = (
        "import sys, planner.guidance\n"
        "print(','.join(sorted(m for m in sys.modules "
        "if m.split('.')[0] in ('zenoh', 'msgpack', 'rerun'))))"
    )
    root = Path(__file__).resolve().parents[2]
    out = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        cwd=root,
        timeout=60,
        check=False,
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == ""


def test_nodes_from_reach_every_node_from_a_robot_inside_the_graph_margin():
    # a robot 0.408 m from a pole (inside the graph's 0.42 m inflation, outside the 0.4 m disc)
    rm = RoadMap((0.1, 0.1, 3.7, 4.5), [Disc((0.9, 2.3), 0.4, "pole")])
    nodes, dist = rm.nodes_from((0.55, 2.51))
    assert len(nodes) == len(rm.nodes)
    straight = np.hypot(*(nodes - np.array([0.55, 2.51])).T)
    assert np.all(dist >= straight - 1e-9)


def _dijkstra_reference(weights: np.ndarray, d0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Textbook dense Dijkstra: settle the unsettled node of least D (lowest index among
    equals), relax the strictly shorter paths to the unsettled nodes."""
    dist, hop = d0.astype(float).copy(), np.full(d0.size, -1)
    done = np.zeros(d0.size, dtype=bool)
    while True:
        masked = np.where(done, np.inf, dist)
        u = int(np.argmin(masked))
        if not math.isfinite(masked[u]):
            return dist, hop
        done[u] = True
        for v in range(d0.size):
            if not done[v] and weights[u, v] + dist[u] < dist[v]:
                dist[v], hop[v] = weights[u, v] + dist[u], u


@settings(max_examples=200, deadline=None)
@given(st.integers(2, 14), st.integers(0, 2**32 - 1))
def test_dijkstra_matches_the_textbook_one_ties_included(n: int, seed: int) -> None:
    """Small integer lengths make many equally short paths: the distances and every next hop
    are those of the textbook algorithm, so a symmetric site gets the same waypoints."""
    from stlfleet.planner.guidance import _dijkstra

    rng = np.random.default_rng(seed)
    w = np.where(rng.random((n, n)) < 0.5, rng.integers(0, 3, (n, n)).astype(float), np.inf)
    w = np.minimum(w, w.T)
    np.fill_diagonal(w, np.inf)
    d0 = np.where(rng.random(n) < 0.3, rng.integers(0, 3, n).astype(float), np.inf)
    dist, hop = _dijkstra(w, d0)
    ref_dist, ref_hop = _dijkstra_reference(w, d0)
    assert np.array_equal(dist, ref_dist)
    assert np.array_equal(hop, ref_hop)
