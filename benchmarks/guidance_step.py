"""Build and query time of the guidance road map (planner/guidance.py) on the tight vineyard.

Times the RoadMap build, the first query per shelf (which builds that goal's distance field) and
``waypoint()`` per control step: p50/p90/p99/max over random free start points × the 12 shelves,
without and with a standing person closing the right lane at (3.45, 2.3). Also counts direct
answers and start points from which a shelf is unreachable.

A person who stops somewhere new changes the map. On the site of a generated ``--site-agents``
robot scenario (``stlfleet generate``), the map with a person standing at each of ``--stops``
random places is built from scratch and from the cached map of the poles
(``RoadMap(..., base=...)``), in one run: build time p50/p99 of both, their ratio, and whether the
two maps are the same (nodes and edge lengths).

    python benchmarks/guidance_step.py [--points 5000] [--seed 0] [--site-agents 16]
        [--stops 20] [--out FILE]
"""

from __future__ import annotations

import argparse
import time
import tomllib
from pathlib import Path

import numpy as np
from record import write_json  # benchmarks/record.py
from rich.console import Console
from rich.table import Table

from stlfleet.planner.evaluation import percentiles
from stlfleet.planner.generate import generate
from stlfleet.planner.guidance import Disc, RoadMap
from stlfleet.planner.scenario import parse_scenario
from stlfleet.planner.validation import obstacle_discs

ROOT = Path(__file__).resolve().parents[1]

BOUNDS = (0.1, 0.1, 3.7, 4.5)  # m: 3.8 × 4.6 m arena less a 0.1 m wall margin
POLES = tuple(
    Disc((x, y), 0.4, f"pole {x:.1f},{y:.1f}") for y in (1.2, 2.3, 3.4) for x in (0.9, 1.9, 2.9)
)
SHELVES = tuple((x, y) for y in (0.65, 1.75, 2.85, 3.95) for x in (0.9, 1.9, 2.9))
SHELF_RADIUS = 0.2  # m
PERSON = Disc((3.45, 2.3), 0.35, "person")


def free_points(rm: RoadMap, n: int, rng: np.random.Generator) -> np.ndarray:
    """n uniform points of the arena outside every disc."""
    x0, y0, x1, y1 = rm.bounds
    out: list[np.ndarray] = []
    while sum(len(o) for o in out) < n:
        cand = rng.uniform((x0, y0), (x1, y1), size=(2 * n, 2))
        out.append(np.array([c for c in cand if not rm.blocked(c)]))
    return np.concatenate(out)[:n]


def run_layout(name: str, discs: tuple[Disc, ...], points: int, seed: int, builds: int) -> dict:
    build_ms = []
    for _ in range(builds):
        t0 = time.perf_counter()
        rm = RoadMap(BOUNDS, discs)
        build_ms.append((time.perf_counter() - t0) * 1e3)
    field_ms = []
    for c in SHELVES:
        t0 = time.perf_counter()
        rm.waypoint((BOUNDS[0], BOUNDS[1]), c, SHELF_RADIUS)
        field_ms.append((time.perf_counter() - t0) * 1e3)
    starts = free_points(rm, points, np.random.default_rng(seed))
    query_us: list[float] = []
    direct = unreachable = 0
    for p in starts:
        pt = (float(p[0]), float(p[1]))
        for c in SHELVES:
            t0 = time.perf_counter()
            wp = rm.waypoint(pt, c, SHELF_RADIUS)
            query_us.append((time.perf_counter() - t0) * 1e6)
            if wp is None:
                unreachable += 1
            elif wp.direct:
                direct += 1
    return {
        "layout": name,
        "discs": len(discs),
        "nodes": len(rm.nodes),
        "edges": rm.edge_count,
        "build_ms": percentiles(build_ms),
        "first_query_ms": percentiles(field_ms),
        "query_us": percentiles(query_us),
        "queries": len(query_us),
        "direct": direct,
        "unreachable": unreachable,
    }


def person_stops(n_agents: int, stops: int, seed: int) -> dict:
    """Person maps on a generated site, from scratch and from the poles' map (same run)."""
    sc = parse_scenario(tomllib.loads(generate(n_agents, seed)), "generated")
    bounds, poles = sc.arena.inner, obstacle_discs(sc)
    base = RoadMap(bounds, poles)
    radius = sc.human.safe_distance if sc.human is not None else 0.35
    rng = np.random.default_rng(seed)
    scratch_ms: list[float] = []
    reused_ms: list[float] = []
    same = True
    for p in free_points(base, stops, rng):
        person = Disc((round(float(p[0]), 3), round(float(p[1]), 3)), radius, "person")
        discs = tuple(sorted((*poles, person), key=lambda d: (d.centre, d.radius)))
        t0 = time.perf_counter()
        full = RoadMap(bounds, discs)
        t1 = time.perf_counter()
        reused = RoadMap(bounds, discs, base=base)
        t2 = time.perf_counter()
        scratch_ms.append((t1 - t0) * 1e3)
        reused_ms.append((t2 - t1) * 1e3)
        same = same and np.array_equal(full._weights, reused._weights)
    scratch, reused_p = percentiles(scratch_ms), percentiles(reused_ms)
    return {
        "site": sc.name,
        "poles": len(poles),
        "nodes": len(base.nodes),
        "stops": stops,
        "scratch_ms": scratch,
        "from_base_ms": reused_p,
        "ratio_p50": scratch["p50"] / reused_p["p50"],
        "same_maps": same,
    }


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--points", type=int, default=5000, help="random free start points")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--builds", type=int, default=20, help="RoadMap builds timed per layout")
    ap.add_argument("--site-agents", type=int, default=16, help="robots of the generated site")
    ap.add_argument("--stops", type=int, default=20, help="places a person stops on that site")
    ap.add_argument(
        "--out",
        "--json",
        type=Path,
        default=ROOT / "benchmarks" / "results" / "guidance_step.json",
    )
    args = ap.parse_args()
    results = [
        run_layout("tight", POLES, args.points, args.seed, args.builds),
        run_layout("+ person", (*POLES, PERSON), args.points, args.seed, args.builds),
    ]
    table = Table(title="Guidance road map, tight vineyard, 12 shelves (build and field: p50)")
    for col in (
        "layout",
        "nodes",
        "edges",
        "build ms",
        "field ms",
        "query p50",
        "p90",
        "p99",
        "max µs",
        "direct",
        "none",
    ):
        table.add_column(col, justify="right")
    for r in results:
        q = r["query_us"]
        table.add_row(
            r["layout"],
            str(r["nodes"]),
            str(r["edges"]),
            f"{r['build_ms']['p50']:.1f}",
            f"{r['first_query_ms']['p50']:.2f}",
            f"{q['p50']:.0f}",
            f"{q['p90']:.0f}",
            f"{q['p99']:.0f}",
            f"{q['max']:.0f}",
            f"{r['direct'] / r['queries']:.0%}",
            str(r["unreachable"]),
        )
    Console().print(table)
    stops = person_stops(args.site_agents, args.stops, args.seed)
    print(
        f"person map on {stops['site']} ({stops['poles']} poles, {stops['nodes']} nodes), "
        f"{stops['stops']} stops: from scratch p50/p99 {stops['scratch_ms']['p50']:.1f}/"
        f"{stops['scratch_ms']['p99']:.1f} ms, from the poles' map "
        f"{stops['from_base_ms']['p50']:.1f}/{stops['from_base_ms']['p99']:.1f} ms "
        f"({stops['ratio_p50']:.1f}× faster); same maps: {stops['same_maps']}"
    )
    doc = {
        "numpy": np.__version__,
        "points": args.points,
        "seed": args.seed,
        "results": results,
        "person_stops": stops,
    }
    write_json(args.out, doc)


if __name__ == "__main__":
    main()
