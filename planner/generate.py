"""Generated scenarios for N robots: the vineyard of section V scaled up, as TOML text.

:func:`generate` builds a scenario in the schema of the shipped files from ``n_agents`` and a
seed, with nothing but a seeded :class:`numpy.random.Generator` (same N and seed, same bytes):

* **Arena and poles.** Blocks of east-west vine rows (three poles 0.4 m apart, clearance 0.4 m
  as in the vineyard) laid out ``kx`` blocks across and ``ky`` rows up. Lanes between blocks and
  beside the walls are :data:`LANE` wide (vineyard: 1.0 m side lanes), aisles between rows
  :data:`ROW_PITCH` − 0.8 m (vineyard 0.6 m). ``kx``, ``ky`` are chosen for N so that the arena
  area per robot stays the vineyard's (3.8 × 4.6 m for three) with its aspect ratio.
* **Shelves** beside the rows, at the lanes' sides (never in an aisle, and one per height in a
  lane, so a robot at a shelf leaves room to pass), up to four per robot as in the vineyard.
* **The person** stands in a corner lane and walks 0.6–1.2 m along it between 20 s and 40 s; no
  shelf lies within 1 m of their path and no robot starts within 1.2 m.
* **Start poses** spread out (farthest-point sampling in the lanes), clear of the poles and of
  the shelves.
* **Tasks and commands** keep the vineyard's pattern: "agent 1 and 2 go to my position now" and
  "one agent follow me later" at 45 s. Agent 2 (nearest the person) has one shelf task and so the
  fewest tasks of all, which makes it the one the eq. 35 allocation picks to follow; agent 1 has
  four, with no window open at 45 s; every other agent has four 15 or 30 s windows on the
  vineyard's 15 s grid. Every window leaves :data:`MARGIN` times the top-speed travel time (path
  length on the road map over the scenario's speed limit plus a turn about at the turn-rate
  limit) from where the robot is before — its start, its previous shelf, or the person once the
  "now" command moves its later windows by 15 s — and no two robots are due at one shelf while
  the other may still be there.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from stlfleet.planner.guidance import Disc, RoadMap

__all__ = [
    "COMMAND_TIME",
    "GRAPHS",
    "LINK_RADIUS",
    "MARGIN",
    "GenerateError",
    "arena_blocks",
    "generate",
    "scenario_name",
    "travel_time",
]

AREA_PER_AGENT = 3.8 * 4.6 / 3.0
"""m² of arena per robot in the vineyard (3.8 × 4.6 m, three robots)."""
ASPECT = 4.6 / 3.8
POLES_PER_ROW = 3
POLE_SPACING = 0.4
CLEARANCE = 0.4
ROW_PITCH = 1.6
"""m between the rows of a block: aisles 0.8 m wide for robot centres (vineyard 1.4 m, 0.6 m)."""
LANE = 1.2
"""m between blocks, and between a wall and a block (vineyard side lanes: 1.1 m to the wall)."""
END = 1.0
"""m from the bottom and top walls to the first and last row (vineyard 0.9 m)."""
WALL = 0.1
SIDE = 0.3
"""m from the edge of a lane to a shelf or start centre beside it."""
SHELF_RADIUS = 0.2
AGENT_SAFE = 0.4
HUMAN_SAFE = 0.35
HUMAN_RADIUS = 0.6
U_MAX = (0.5, 0.5)
COMMAND_TIME = 45.0
WINDOW = 15.0
MARGIN = 2.0
"""Every shelf window closes at least MARGIN × the top-speed travel time after the robot can
leave the place before."""
DT = 0.1
HORIZON_S = 3.0
"""s: the NMPC's step and horizon written into the scenario (30 steps of 0.1 s)."""
LINK_RADIUS = round(2 * U_MAX[0] * HORIZON_S + AGENT_SAFE + 0.2, 2)
"""m: the radius graph's radius, 2·v_max·T + d_safe and a margin (3.6 m)."""
COMMAND_MARGIN = 1.25
"""The same for the 15 s of "go to my position now": from agent 1's and 2's shelves before 45 s
to the person, and from the person to agent 1's next shelf."""
INSET = 0.05  # γ∞ of a reach CBF: how far inside a goal disc the robot must get
PATH_CLEAR = 1.0  # m from the person's path to any shelf
START_CLEAR_HUMAN = 1.2
START_CLEAR_SHELF = 0.6
START_SPACING = 0.8
BUFFER = 5.0  # s between two robots' stays at one shelf
TRIES = 20
CANDIDATES = 10  # nearest free shelves timed on the road map for each task


class GenerateError(ValueError):
    """No scenario could be built for these arguments."""


def scenario_name(n_agents: int, seed: int) -> str:
    return f"generated-n{n_agents}-s{seed}"


def _arena_size(kx: int, ky: int) -> tuple[float, float]:
    block = (POLES_PER_ROW - 1) * POLE_SPACING + 2.0 * CLEARANCE
    return (round(LANE + kx * (block + LANE), 2), round(2.0 * END + (ky - 1) * ROW_PITCH, 2))


def arena_blocks(n_agents: int) -> tuple[int, int]:
    """(kx, ky): blocks across and rows up whose arena has the vineyard's area per robot and
    aspect ratio most nearly (both in log terms, area first)."""
    target = n_agents * AREA_PER_AGENT
    best: tuple[float, int, int] | None = None
    for kx in range(1, 60):
        for ky in range(1, 120):
            w, h = _arena_size(kx, ky)
            cost = abs(math.log(w * h / target)) + 0.3 * abs(math.log(h / w / ASPECT))
            if best is None or cost < best[0] - 1e-12:
                best = (cost, kx, ky)
    assert best is not None
    return best[1], best[2]


def travel_time(
    roadmap,
    p: Sequence[float],
    centre: Sequence[float],
    radius: float,
    u_max: Sequence[float] = U_MAX,
) -> float:
    """Seconds for a unicycle at top speed from ``p`` into the disc (``centre``, ``radius``):
    the road-map path to γ∞ inside the disc over u_max[0], plus a turn about (π) at u_max[1]."""
    goal = radius - min(INSET, radius / 2.0)
    d = roadmap.distance((float(p[0]), float(p[1])), tuple(map(float, centre)), goal)
    if not math.isfinite(d):
        return math.inf
    return max(d - goal, 0.0) / u_max[0] + math.pi / u_max[1]


@dataclass
class _Visit:
    label: str  # a shelf name, or "person"
    centre: tuple[float, float]
    radius: float
    a: float  # window in mission time, after the "now" command's delay
    b: float
    release: float  # the robot can head here from max(previous deadline, release)
    written: tuple[float, float] | None = None  # the window in the file (None: a command's)


@dataclass
class _Agent:
    start: tuple[float, float, float]
    visits: list[_Visit] = field(default_factory=list)


_ROADMAPS: dict[tuple[int, int], RoadMap] = {}


def _roadmap(
    kx: int, ky: int, inner: tuple[float, ...], poles: tuple[tuple[float, float], ...]
) -> RoadMap:
    """The generator's own road map of a layout: 8-gons around the poles instead of the
    planner's 16-gons, so paths come out up to 8 % longer (travel times err on the safe side)
    and the map is four times smaller to search."""
    rm = _ROADMAPS.get((kx, ky))
    if rm is None:
        rm = RoadMap(inner, [Disc(c, CLEARANCE) for c in poles], vertices=8)
        _ROADMAPS[(kx, ky)] = rm
    return rm


def _r(x: float) -> float:
    return round(float(x), 2) + 0.0


class _Builder:
    def __init__(self, n: int, rng: np.random.Generator) -> None:
        self.n, self.rng = n, rng
        self.kx, self.ky = arena_blocks(n)
        self.w, self.h = _arena_size(self.kx, self.ky)
        block = (POLES_PER_ROW - 1) * POLE_SPACING + 2.0 * CLEARANCE
        self.rows = [_r(END + r * ROW_PITCH) for r in range(self.ky)]
        self.aisles = [_r(END + (r + 0.5) * ROW_PITCH) for r in range(self.ky - 1)]
        self.poles: list[tuple[float, float]] = []
        self.lanes: list[tuple[float, float]] = []  # free band of robot centres, x0..x1
        for bx in range(self.kx + 1):
            left = WALL if bx == 0 else LANE + bx * (block + LANE) - LANE
            right = self.w - WALL if bx == self.kx else LANE + bx * (block + LANE)
            self.lanes.append((_r(left), _r(right)))
        for bx in range(self.kx):
            x0 = LANE + bx * (block + LANE) + CLEARANCE
            for y in self.rows:
                for i in range(POLES_PER_ROW):
                    self.poles.append((_r(x0 + i * POLE_SPACING), y))
        self.inner = (WALL, WALL, self.w - WALL, self.h - WALL)
        self.roadmap = _roadmap(self.kx, self.ky, self.inner, tuple(self.poles))
        self._times: dict[tuple, float] = {}

    # -- geometry ---------------------------------------------------------------------------

    def time(
        self, p: Sequence[float], centre: Sequence[float], radius: float, *, field_at_p: bool = True
    ) -> float:
        """:func:`travel_time` from ``p`` into the disc (``centre``, ``radius``). Paths on the road
        map are as long both ways, so with ``field_at_p`` the path is searched from the disc to
        ``p`` instead, which lets many shelves be timed from one position on one distance field."""
        key = (p[0], p[1], centre[0], centre[1], radius, field_at_p)
        t = self._times.get(key)
        if t is None:
            if field_at_p:
                t = travel_time(self.roadmap, centre, p, radius)
            else:
                t = travel_time(self.roadmap, p, centre, radius)
            self._times[key] = t
        return t

    def person(self) -> tuple[tuple[float, float], tuple[float, float]]:
        """Start and end (at 40 s, standing there at the command time) of the person's walk."""
        lane = self.lanes[0] if self.rng.random() < 0.5 else self.lanes[-1]
        x = _r((lane[0] + lane[1]) / 2.0)
        y0 = _r(WALL + 0.25)
        walk = _r(0.6 + 0.1 * int(self.rng.integers(0, 7)))
        if self.rng.random() < 0.5:
            return (x, y0), (x, _r(y0 + walk))
        return (x, _r(self.h - y0)), (x, _r(self.h - y0 - walk))

    def shelf_slots(self) -> list[tuple[float, float]]:
        """Shelf positions beside the rows: in every lane at each row's and aisle's height, at
        one side of the lane (the block's side for the outer lanes); in the outer lanes also at
        the two ends, on the wall's side."""
        slots = []
        last = len(self.lanes) - 1
        end_ys = [_r(WALL + SIDE), _r(self.h - WALL - SIDE)]
        for j, (x0, x1) in enumerate(self.lanes):
            for y in sorted(self.rows + self.aisles):
                if j == 0:
                    x = x1 - SIDE
                elif j == last:
                    x = x0 + SIDE
                else:
                    x = x0 + SIDE if self.rng.random() < 0.5 else x1 - SIDE
                slots.append((_r(x), y))
            if j in (0, last):
                x = x0 + SIDE if j == 0 else x1 - SIDE
                slots += [(_r(x), y) for y in end_ys]
        return slots

    def start_candidates(self) -> list[tuple[float, float]]:
        out = []
        # half-way between the shelf heights (rows and aisles)
        ys = np.arange(END - ROW_PITCH / 4.0, self.h - END + ROW_PITCH / 4.0 + 1e-9, ROW_PITCH / 2)
        for x0, x1 in self.lanes:
            for x in (x0 + SIDE, x1 - SIDE):
                out += [(_r(x), _r(y)) for y in ys]
        return out


def _segment_distance(p: Sequence[float], a: Sequence[float], b: Sequence[float]) -> float:
    pa, ba = np.subtract(p, a), np.subtract(b, a)
    t = float(np.clip(pa @ ba / max(float(ba @ ba), 1e-12), 0.0, 1.0))
    return float(np.linalg.norm(pa - t * ba))


def _overlaps(spans: list[tuple[float, float]], s: float, e: float) -> bool:
    return any(s < e2 + BUFFER and s2 < e + BUFFER for s2, e2 in spans)


class _Plan:
    """One attempt at a full scenario; raises GenerateError when it gets stuck."""

    def __init__(self, n: int, rng: np.random.Generator) -> None:
        self.b = _Builder(n, rng)
        self.rng = rng
        self.n = n
        b = self.b
        self.h0, self.h1 = b.person()
        slots = [s for s in b.shelf_slots() if _segment_distance(s, self.h0, self.h1) >= PATH_CLEAR]
        if len(slots) > 4 * n:
            keep = np.sort(rng.choice(len(slots), size=4 * n, replace=False))
            slots = [slots[k] for k in keep]
        slots.sort()
        self.shelves = {f"shelf {k + 1}": c for k, c in enumerate(slots)}
        self.spans: dict[str, list[tuple[float, float]]] = {k: [] for k in self.shelves}
        self.starts = self._starts()

    def _starts(self) -> list[tuple[float, float]]:
        cands = [
            c
            for c in self.b.start_candidates()
            if _segment_distance(c, self.h0, self.h1) >= START_CLEAR_HUMAN
            and all(math.dist(c, s) >= START_CLEAR_SHELF for s in self.shelves.values())
        ]
        if len(cands) < self.n:
            raise GenerateError(f"room for {len(cands)} start poses, not {self.n}")
        pts = np.asarray(cands)
        chosen = [int(self.rng.integers(len(cands)))]
        dmin = np.linalg.norm(pts - pts[chosen[0]], axis=1)
        for _ in range(self.n - 1):
            # farthest from those chosen; a little noise breaks ties by the seed
            k = int(np.argmax(dmin + 1e-3 * self.rng.random(len(cands))))
            if dmin[k] < START_SPACING:
                raise GenerateError(f"no room for {self.n} starts {START_SPACING:g} m apart")
            chosen.append(k)
            dmin = np.minimum(dmin, np.linalg.norm(pts - pts[k], axis=1))
        return [cands[k] for k in chosen]

    # -- scheduling --------------------------------------------------------------------------

    def _feasible(self, prev: Sequence[float], v: _Visit, prev_b: float) -> bool:
        budget = v.b - max(prev_b, v.release)
        return MARGIN * self.b.time(prev, v.centre, v.radius) <= budget

    def _pick(
        self,
        prev: Sequence[float],
        prev_label: str,
        prev_b: float,
        a: float,
        b: float,
        release: float,
        stay: tuple[float, float],
        allowed: Sequence[str],
        then: tuple[float, float, float] | None = None,
        wide: bool = False,
    ) -> str | None:
        """A free shelf reachable in time for the window [a, b], near ``prev``; ``then`` is a
        (x, y, budget) the robot must also be able to reach from the shelf."""
        options = []
        free = [n for n in allowed if n != prev_label and not _overlaps(self.spans[n], *stay)]
        free.sort(key=lambda n: (math.dist(prev, self.shelves[n]), n))
        for name in free[: CANDIDATES * (3 if wide else 1)]:
            c = self.shelves[name]
            lower = (math.dist(prev, c) - SHELF_RADIUS) / U_MAX[0]
            if lower * MARGIN > b - max(prev_b, release):
                continue
            v = _Visit(name, c, SHELF_RADIUS, a, b, release)
            if not self._feasible(prev, v, prev_b):
                continue
            if then is not None:
                t_then = self.b.time(c, then[:2], HUMAN_RADIUS, field_at_p=False)
                if t_then * COMMAND_MARGIN > then[2]:
                    continue
            options.append((self.b.time(prev, c, SHELF_RADIUS), name))
        if not options:
            return None
        options.sort()
        near = options[:4]
        return near[int(self.rng.integers(len(near)))][1]

    def _reserve(self, agent: _Agent) -> None:
        vs = agent.visits
        for k, v in enumerate(vs):
            if v.label == "person":
                continue
            s = vs[k - 1].b if k else 0.0
            e = vs[k + 1].b if k + 1 < len(vs) else math.inf
            self.spans[v.label].append((s, e))

    def build(self) -> tuple[dict[int, _Agent], float]:
        b, rng = self.b, self.rng
        p45 = self.h1
        by_p45 = sorted(
            range(self.n),
            key=lambda i: (b.time(self.starts[i], p45, HUMAN_RADIUS, field_at_p=False), i),
        )
        names = list(self.shelves)
        near = sorted(
            (n for n in names if math.dist(self.shelves[n], p45) <= 3.5),
            key=lambda n: (b.time(p45, self.shelves[n], SHELF_RADIUS), n),
        )
        if len(near) < 3:
            raise GenerateError("fewer than three shelves near the person")
        agents: dict[int, _Agent] = {}
        # agent 2: one shelf task next to the person, then the two commands
        i2 = by_p45[0]
        a2 = _Agent((*self.starts[i2], self._heading()))
        shelf = self._pick(
            self.starts[i2], "", 0.0, 15.0, 30.0, 0.0, (0.0, 60.0), near[:3], (*p45, WINDOW)
        )
        if shelf is None:
            raise GenerateError("agent 2 cannot reach a shelf by the person in time")
        a2.visits.append(_Visit(shelf, self.shelves[shelf], SHELF_RADIUS, 15, 30, 0, (15, 30)))
        a2.visits.append(_Visit("person", p45, HUMAN_RADIUS, 45, 60, COMMAND_TIME))
        a2.visits.append(_Visit("person", p45, HUMAN_RADIUS, 60, 75, 60))
        self._reserve(a2)
        agents[2] = a2
        # agent 1: four tasks, none open at the command time; the later three move by 15 s
        i1 = by_p45[1]
        a1 = _Agent((*self.starts[i1], self._heading()))
        written = [(15.0, 30.0), (60.0, 75.0), (90.0, 105.0), (120.0, 135.0)]
        prev, prev_label, prev_b = self.starts[i1], "", 0.0
        for k, (wa, wb) in enumerate(written):
            shift = WINDOW if wa > COMMAND_TIME else 0.0
            ea, eb = wa + shift, wb + shift
            nxt = written[k + 1][1] + WINDOW if k + 1 < len(written) else math.inf
            if k == 0:
                shelf = self._pick(prev, "", 0.0, ea, eb, 0.0, (0.0, 60.0), near, (*p45, WINDOW))
            else:
                release = 60.0 if k == 1 else 0.0
                pb = 60.0 if k == 1 else prev_b
                if k == 1:
                    prev = p45
                pool = near if k == 1 else names
                shelf = self._pick(
                    prev,
                    prev_label,
                    pb,
                    ea,
                    eb,
                    release,
                    (pb, nxt),
                    pool,
                    (*p45, WINDOW * COMMAND_MARGIN) if k == 1 else None,
                )
            if shelf is None:
                raise GenerateError(f"agent 1 task {k + 1}: no shelf in time")
            if k == 1:
                a1.visits.append(_Visit("person", p45, HUMAN_RADIUS, 45, 60, COMMAND_TIME))
            a1.visits.append(
                _Visit(shelf, self.shelves[shelf], SHELF_RADIUS, ea, eb, 0.0, (wa, wb))
            )
            prev, prev_label, prev_b = self.shelves[shelf], shelf, eb
        self._reserve(a1)
        agents[1] = a1
        # everyone else, in id order by position, scheduled in a random order
        rest = sorted((self.starts[i] for i in by_p45[2:]), key=lambda c: (c[0], c[1]))
        far = [n for n in names if math.dist(self.shelves[n], p45) > 1.5]
        for i in rng.permutation(len(rest)):
            agents[3 + int(i)] = self._schedule(rest[int(i)], far, int(i) + 3)
        end = max(v.b for ag in agents.values() for v in ag.visits)
        return dict(sorted(agents.items())), end

    def _heading(self) -> float:
        return float(self.rng.integers(-1, 3)) * math.pi / 2.0

    def _schedule(self, start: tuple[float, float], pool: list[str], aid: int) -> _Agent:
        wins: list[tuple[float, float]] = []
        a = WINDOW
        for _ in range(4):
            length = 2 * WINDOW if self.rng.random() < 0.2 else WINDOW
            wins.append((a, a + length))
            a += length + (2 * WINDOW if self.rng.random() < 0.2 else WINDOW)
        agent = _Agent((*start, self._heading()))
        k, pushes = 0, 0
        prev, prev_label, prev_b = start, "", 0.0
        while k < len(wins):
            wa, wb = wins[k]
            nxt = wins[k + 1][1] if k + 1 < len(wins) else math.inf
            shelf = self._pick(
                prev, prev_label, prev_b, wa, wb, 0.0, (prev_b, nxt), pool, wide=pushes >= 3
            )
            if shelf is None:
                pushes += 1
                if pushes > 10:
                    raise GenerateError(f"agent {aid}: no shelf free in time")
                wins[k:] = [(x + WINDOW, y + WINDOW) for x, y in wins[k:]]
                continue
            c = self.shelves[shelf]
            agent.visits.append(_Visit(shelf, c, SHELF_RADIUS, wa, wb, 0.0, (wa, wb)))
            prev, prev_label, prev_b = c, shelf, wb
            k += 1
        self._reserve(agent)
        return agent


def _num(x: float) -> str:
    """A number as TOML: integers without a fraction, others to the centimetre."""
    x = round(float(x), 2) + 0.0
    return str(int(x)) if x == int(x) else f"{x:.2f}".rstrip("0")


def _pair(p: Sequence[float]) -> str:
    return f"[{_num(p[0])}, {_num(p[1])}]"


GRAPHS = ("radius", "complete")
"""The communication graphs a generated scenario can have (the layout does not depend on it)."""


def generate(n_agents: int, seed: int, graph: str = "radius") -> str:
    """The TOML text of a generated scenario for ``n_agents`` ≥ 2 robots and ``seed`` ≥ 0, with
    a radius communication graph of :data:`LINK_RADIUS` (or ``graph="complete"``)."""
    if graph not in GRAPHS:
        raise GenerateError(f"the graph is one of {', '.join(GRAPHS)}, got {graph!r}")
    if isinstance(n_agents, bool) or not isinstance(n_agents, int) or n_agents < 2:
        raise GenerateError(f"needs at least 2 agents, got {n_agents!r}")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise GenerateError(f"the seed must be an integer ≥ 0, got {seed!r}")
    last: GenerateError | None = None
    for attempt in range(TRIES):
        rng = np.random.default_rng([seed, n_agents, attempt])
        try:
            plan = _Plan(n_agents, rng)
            agents, end = plan.build()
        except GenerateError as exc:
            last = exc
            continue
        return _render(plan, agents, end, n_agents, seed, graph)
    raise GenerateError(f"no scenario for {n_agents} agents, seed {seed}: {last}")


def _render(
    plan: _Plan, agents: dict[int, _Agent], end: float, n: int, seed: int, graph: str
) -> str:
    b = plan.b
    duration = 10.0 * math.ceil((end + 20.0) / 10.0)
    out: list[str] = []
    add = out.append
    add(
        f"# A generated vineyard for {n} robots (seed {seed}): a {_num(b.w)} m × {_num(b.h)} m "
        f"arena, {b.kx} × {b.ky} vine rows of {POLES_PER_ROW} poles, {len(plan.shelves)} shelves "
        "beside the rows,"
    )
    add(
        "# a person walking between 20 s and 40 s and the two commands of section V at 45 s. "
        f"Written by `stlfleet generate --agents {n} --seed {seed}`."
    )
    add("# Units: metres, seconds, radians.")
    add("")
    add("[scenario]")
    add(f'name = "{scenario_name(n, seed)}"')
    add(f"duration = {duration:.1f}")
    add(f"agent_safe_distance = {_num(AGENT_SAFE)}")
    add("")
    add("[arena]")
    add(f"size = {_pair((b.w, b.h))}")
    add(f"wall_margin = {_num(WALL)}")
    for k, c in enumerate(b.poles):
        add("")
        add("[[obstacles]]")
        add(f'name = "pole {k + 1}"')
        add(f"center = {_pair(c)}")
        add(f"clearance = {_num(CLEARANCE)}")
    for name, c in plan.shelves.items():
        add("")
        add("[[places]]")
        add(f'name = "{name}"')
        add(f"center = {_pair(c)}")
    for aid, ag in agents.items():
        add("")
        add("[[agents]]")
        add(f"id = {aid}")
        x, y, th = ag.start
        add(f"start = [{_num(x)}, {_num(y)}, {float(th)!r}]")
        add('dynamics = "unicycle"')
        add(f"u_max = {_pair(U_MAX)}")
        add("tasks = [")
        for v in ag.visits:
            if v.written is None:
                continue
            wa, wb = v.written
            add(f'  {{ op = "F", place = "{v.label}", window = [{_num(wa)}, {_num(wb)}] }},')
        add("]")
    add("")
    add("[human]")
    path = [(0.0, *plan.h0), (20.0, *plan.h0), (40.0, *plan.h1)]
    add("path = [" + ", ".join(f"[{_num(t)}, {_num(x)}, {_num(y)}]" for t, x, y in path) + "]")
    add(f"safe_distance = {_num(HUMAN_SAFE)}")
    add('predictor = "constant_velocity"')
    for text in ("agent 1 and 2 go to my position now", "one agent follow me later"):
        add("")
        add("[[commands]]")
        add(f"t = {COMMAND_TIME:.1f}")
        add(f'text = "{text}"')
    add("")
    add("[communication]")
    # neighbours are the robots that can come within d_safe of each other over the horizon
    # (both at top speed), plus a margin; any other is avoided as a disc that cannot bind
    add(f'graph = "{graph}"')
    if graph == "radius":
        add(f"radius = {_num(LINK_RADIUS)}")
    add("")
    add("[nmpc]")
    add(f"dt = {_num(DT)}")
    add(f"horizon = {round(HORIZON_S / DT)}")
    add("w_u1 = 1.0")
    add("w_u2 = 10.0")
    add("w_eps_h = 1e6")
    add("w_eps_s = 1e3")
    add('solver = "fatrop"')
    add("")
    add("[priority]")
    add("w_d = 100.0")
    add("w_s = 10.0")
    add("w_n = 100.0")
    add("w_t = 1.0")
    add("")
    add("[commands_defaults]")
    add(f"window = {WINDOW:.1f}")
    add(f"human_radius = {_num(HUMAN_RADIUS)}")
    add(f"human_safe = {_num(HUMAN_SAFE)}")
    return "\n".join(out) + "\n"
