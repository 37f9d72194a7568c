"""The report's PNG figures, drawn with matplotlib's object API on the Agg canvas (no display).

* :func:`plot_trajectories` — the arena, poles with their clearance discs, numbered shelves, the
  paths of every robot and the human with start and end markers (Fig. 4f);
* :func:`plot_cbf` — CBF values over mission time in four rows, like Fig. 4: original soft
  tasks, human soft tasks, pole avoidance (minimum over the poles), agent and human avoidance;
* :func:`plot_solve_times` — per-agent NMPC solve-time histogram and CDF (cf. Fig. 5).
"""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Circle, Rectangle
from matplotlib.patheffects import withStroke

from stlfleet.planner.scenario import Scenario
from stlfleet.planner.stl import HARD_AGENT, HARD_HUMAN, HARD_OBSTACLE, SOFT_HUMAN, SOFT_ORIGINAL
from stlfleet.protocol.events import CommandSent, CommandUnderstood
from stlfleet.report.analysis import CbfLine, cbf_lines, command_texts
from stlfleet.report.run import RunData

DPI = 130
HUMAN_COLOR = "#222222"
LINESTYLES = ("-", "--", "-.", ":")
HALO = [withStroke(linewidth=2.5, foreground="white")]


def agent_color(run: RunData, aid: int) -> str:
    palette = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b", "#e377c2")
    return palette[run.agent_ids.index(aid) % len(palette)] if aid in run.agent_ids else "grey"


def _new_figure(w: float, h: float) -> Figure:
    fig = Figure(figsize=(w, h), dpi=DPI)
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Figure, path: Path) -> None:
    fig.savefig(path, format="png", dpi=DPI, facecolor="white")


def _command_times(run: RunData) -> list[tuple[float, str]]:
    texts = command_texts(run)
    seen: dict[str, float] = {}
    for e in run.events:
        if isinstance(e, CommandSent | CommandUnderstood):
            seen[e.command_id] = min(seen.get(e.command_id, math.inf), e.t)
    return sorted((t, texts.get(cid, cid)) for cid, t in seen.items())


def plot_trajectories(run: RunData, path: Path) -> None:
    s = run.scenario
    w, h = s.arena.width, s.arena.height
    fig = _new_figure(9.0, 7.6)
    ax = fig.add_axes((0.07, 0.07, 0.6, 0.87))
    _draw_arena(ax, s)
    handles = _draw_paths(ax, run)
    _legend(ax, handles, s)
    ax.set_xlim(-0.15, w + 0.15)
    ax.set_ylim(-0.15, h + 0.15)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.grid(True, color="#eeeeee", lw=0.6, zorder=0)
    ax.set_axisbelow(True)
    ax.set_title(f"{s.name}: trajectories, t = 0–{run.duration:g} s", fontsize=11)
    _save(fig, path)


def _draw_arena(ax: Any, s: Scenario) -> None:
    """The arena outline and wall margin, the poles with their clearance discs, the shelves."""
    w, h = s.arena.width, s.arena.height
    ax.add_patch(Rectangle((0, 0), w, h, fill=False, edgecolor="black", lw=1.6, zorder=1))
    m = s.arena.wall_margin
    if m > 0:
        ax.add_patch(
            Rectangle(
                (m, m),
                w - 2 * m,
                h - 2 * m,
                fill=False,
                edgecolor="#999999",
                lw=0.8,
                ls=(0, (4, 3)),
                zorder=1,
            )
        )
    for o in s.obstacles:
        ax.add_patch(
            Circle(
                o.center,
                o.clearance,
                facecolor="#d9d9d9",
                alpha=0.45,
                edgecolor="#888888",
                lw=0.8,
                ls="--",
                zorder=2,
            )
        )
    if s.obstacles:
        c = np.asarray([o.center for o in s.obstacles])
        ax.plot(c[:, 0], c[:, 1], "s", color="#5b3a1a", ms=6, zorder=5)
    for name, p in s.places.items():
        ax.add_patch(
            Circle(p.center, p.radius, facecolor="#fff2b3", edgecolor="#c9a100", lw=1.0, zorder=3)
        )
        num = re.search(r"\d+$", name)
        ax.text(
            p.center[0],
            p.center[1],
            num.group(0) if num else name,
            ha="center",
            va="center",
            fontsize=8.5,
            fontweight="bold",
            color="#6b5400",
            zorder=7,
            path_effects=HALO,
        )


def _draw_paths(ax: Any, run: RunData) -> list[Any]:
    """The robots' and the human's paths with start and end markers; their legend handles."""
    s = run.scenario
    handles = []
    for a in s.agents:
        samples = run.trajectories.get(a.body)
        if samples is None or samples.size == 0:
            continue
        col = agent_color(run, a.id)
        ax.plot(samples[:, 1], samples[:, 2], "-", color=col, lw=1.6, alpha=0.9, zorder=6)
        ax.plot(*samples[0, 1:3], "o", color=col, ms=12, mec="white", mew=1.2, zorder=8)
        ax.plot(*samples[-1, 1:3], "^", color=col, ms=10, mec="black", mew=0.8, zorder=8)
        ax.annotate(
            f"{a.id}",
            samples[0, 1:3],
            xytext=(0, 0),
            textcoords="offset points",
            ha="center",
            va="center",
            fontsize=7.5,
            color="white",
            fontweight="bold",
            zorder=9,
        )
        handles.append(Line2D([], [], color=col, lw=2, label=f"agent {a.id}"))
    if s.human is not None:
        hs = run.trajectories.get(s.human.body)
        if hs is not None and hs.size:
            ax.plot(hs[:, 1], hs[:, 2], "--", color=HUMAN_COLOR, lw=1.6, zorder=6)
            ax.plot(*hs[0, 1:3], "o", color="white", mec=HUMAN_COLOR, mew=1.5, ms=9, zorder=8)
            ax.plot(*hs[-1, 1:3], "^", color="white", mec=HUMAN_COLOR, mew=1.5, ms=10, zorder=8)
            ax.add_patch(
                Circle(
                    hs[-1, 1:3],
                    s.human.safe_distance,
                    fill=False,
                    edgecolor=HUMAN_COLOR,
                    lw=0.8,
                    ls=":",
                    zorder=6,
                )
            )
            handles.append(Line2D([], [], color=HUMAN_COLOR, lw=1.6, ls="--", label="human"))
    return handles


def _legend(ax: Any, handles: list[Any], s: Scenario) -> None:
    handles = [
        *handles,
        Line2D([], [], ls="", marker="o", color="grey", mec="white", ms=11, label="start (id)"),
        Line2D([], [], ls="", marker="^", color="grey", mec="black", ms=10, label="end"),
        Line2D([], [], ls="", marker="s", color="#5b3a1a", ms=6, label="pole"),
        Circle(
            (0, 0), 1, facecolor="#d9d9d9", edgecolor="#888888", ls="--", label="pole clearance"
        ),
        Circle((0, 0), 1, facecolor="#fff2b3", edgecolor="#c9a100", label="shelf (number)"),
    ]
    if s.human is not None:
        handles.append(
            Line2D([], [], ls=":", color=HUMAN_COLOR, lw=0.8, label="human safe distance (end)")
        )
    ax.legend(
        handles=handles, loc="upper left", bbox_to_anchor=(1.03, 1.0), fontsize=9, frameon=False
    )


ROWS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("(a) original soft tasks", (SOFT_ORIGINAL,)),
    ("(b) human soft tasks", (SOFT_HUMAN,)),
    ("(c) obstacle hard tasks (min over poles)", (HARD_OBSTACLE,)),
    ("(d) agent & human avoidance, hard", (HARD_HUMAN, HARD_AGENT)),
)
"""The rows of the CBF figure (Fig. 4): a title and the task groups drawn in it."""

_AVOID_ROW = ROWS[-1][0]


def _rows(run: RunData) -> dict[str, list[CbfLine]]:
    groups = cbf_lines(run)
    out = {}
    for title, members in ROWS:
        lines = [line for g in members for line in groups[g]]
        if len(members) > 1:
            lines.sort(key=lambda line: (line.agent, line.style))
        out[title] = lines
    return out


CBF_NOTE = (
    "b = h(x) − γ(t) from the agents' telemetry (gaps: task not engaged); b < 0 shaded; "
    "dotted verticals: human commands.\nRow (d): dashed = avoid the human (HC3, hard CBF); "
    "dash-dot = hard tasks from commands; "
    "solid = ‖p_i − p_j‖ − d_safe to the nearest higher-priority agent j (δ_j < δ_i), from "
    "the trajectories\n(the safe-tunnel tasks are not in the telemetry; none while agent i "
    "has the highest priority)."
)


def plot_cbf(run: RunData, path: Path) -> None:
    groups = _rows(run)
    fig = _new_figure(12.0, 11.0)
    axes = fig.subplots(len(groups), 1, sharex=True)
    fig.subplots_adjust(left=0.07, right=0.70, top=0.94, bottom=0.105, hspace=0.2)
    t_end = max(run.duration, 1e-9)
    cmds = _command_times(run)
    for ax, (group, lines) in zip(axes, groups.items(), strict=True):
        _cbf_row(ax, run, group, lines)
        for t, _ in cmds:
            ax.axvline(t, color="#7f7f7f", lw=0.9, ls=":", zorder=1)
        ax.set_xlim(0.0, t_end)
    by_time: dict[float, list[int]] = {}
    for k, (t, _) in enumerate(cmds, start=1):
        by_time.setdefault(round(t, 3), []).append(k)
    for t, ks in by_time.items():
        axes[0].annotate(
            ", ".join(f"HC{k}" for k in ks),
            (t, 1.0),
            xycoords=("data", "axes fraction"),
            xytext=(2, 2),
            textcoords="offset points",
            fontsize=7,
            color="#555555",
            va="bottom",
        )
    axes[-1].set_xlabel("mission time t (s)")
    fig.text(0.07, 0.012, CBF_NOTE, fontsize=7.5, color="#444444", va="bottom")
    fig.suptitle(f"{run.scenario.name}: CBF evolution (cf. Fig. 4)", fontsize=12)
    _save(fig, path)


def _cbf_row(ax: Any, run: RunData, group: str, lines: list[CbfLine]) -> None:
    """One row of the CBF figure: its curves, the zero line, b < 0 shaded, its legend."""
    per_agent: dict[int, int] = {}
    for line in lines:
        k = per_agent.get(line.agent, 0)
        per_agent[line.agent] = k + 1
        style = line.style if group == _AVOID_ROW else LINESTYLES[k % len(LINESTYLES)]
        ax.plot(
            line.t,
            line.values,
            ls=style,
            color=agent_color(run, line.agent),
            lw=1.3,
            label=f"A{line.agent} {line.label}"
            + ("" if np.isfinite(line.values).any() else " (none in this run)"),
        )
    ax.axhline(0.0, color="black", lw=1.0, zorder=1)
    finite = np.concatenate([ln.values[np.isfinite(ln.values)] for ln in lines] or [np.empty(0)])
    if finite.size:
        lo, hi = float(finite.min()), float(finite.max())
        pad = 0.08 * max(hi - lo, 0.1)
        ax.set_ylim(min(lo, 0.0) - pad, max(hi, 0.0) + pad)
    else:
        ax.set_ylim(-0.5, 0.5)
        ax.text(
            0.5,
            0.75,
            "no tasks of this group in the run",
            transform=ax.transAxes,
            ha="center",
            va="center",
            color="grey",
        )
    ax.axhspan(ax.get_ylim()[0], 0.0, color="#ffe5e5", zorder=0)
    ax.set_title(group, loc="left", fontsize=10)
    ax.set_ylabel("CBF b" if group != _AVOID_ROW else "b / margin (m)")
    ax.grid(True, color="#eeeeee", lw=0.6)
    if lines:
        ax.legend(
            loc="upper left",
            bbox_to_anchor=(1.01, 1.02),
            fontsize=7,
            frameon=False,
            ncol=2 if len(lines) > 10 else 1,
            handlelength=2.6,
        )


def plot_solve_times(run: RunData, path: Path) -> None:
    fig = _new_figure(12.0, 4.6)
    ax_h, ax_c = fig.subplots(1, 2)
    fig.subplots_adjust(left=0.06, right=0.98, top=0.88, bottom=0.13, wspace=0.18)
    data = {
        aid: tel.solve_ms[np.isfinite(tel.solve_ms)]
        for aid, tel in sorted(run.telemetry.items())
        if aid in run.agent_ids
    }
    data = {aid: v for aid, v in data.items() if v.size}
    if not data:
        for ax in (ax_h, ax_c):
            ax.text(
                0.5,
                0.5,
                "no solve times in telemetry.jsonl",
                transform=ax.transAxes,
                ha="center",
                va="center",
                color="grey",
            )
        _save(fig, path)
        return
    allv = np.concatenate(list(data.values()))
    x_max = float(np.percentile(allv, 99.5)) * 1.15
    bins = np.linspace(0.0, x_max, 50)
    for aid, v in data.items():
        col = agent_color(run, aid)
        p50, p99 = np.percentile(v, [50, 99])
        ax_h.hist(
            np.clip(v, 0.0, x_max),
            bins=bins,
            histtype="step",
            lw=1.5,
            color=col,
            label=f"agent {aid}: p50 {p50:.1f}, p99 {p99:.1f}, max {v.max():.1f} ms",
        )
        xs = np.sort(v)
        ax_c.step(
            xs,
            np.arange(1, xs.size + 1) / xs.size,
            where="post",
            color=col,
            lw=1.5,
            label=f"agent {aid}",
        )
    mean = _mean_per_step(run, set(data))
    if mean.size:
        xs = np.sort(mean)
        ax_c.step(
            xs,
            np.arange(1, xs.size + 1) / xs.size,
            where="post",
            color="black",
            lw=1.5,
            ls="--",
            label="mean over agents per step",
        )
    ax_h.set_xlim(0.0, x_max)
    ax_h.set_xlabel("NMPC solve time per step (ms)")
    ax_h.set_ylabel("steps")
    ax_h.set_title(f"histogram (times > {x_max:.0f} ms counted in the last bin)", fontsize=10)
    ax_h.legend(fontsize=8, frameon=False)
    ax_c.set_xlim(0.0, x_max)
    ax_c.set_ylim(0.0, 1.02)
    ax_c.set_xlabel("NMPC solve time per step (ms)")
    ax_c.set_ylabel("fraction of steps ≤ x")
    ax_c.set_title("cumulative distribution (cf. Fig. 5)", fontsize=10)
    ax_c.legend(fontsize=8, frameon=False, loc="lower right")
    for ax in (ax_h, ax_c):
        ax.grid(True, color="#eeeeee", lw=0.6)
    fig.suptitle(f"{run.scenario.name}: solve times ({allv.size} agent steps)", fontsize=12)
    _save(fig, path)


def _mean_per_step(run: RunData, agents: set[int]) -> np.ndarray:
    sums: dict[float, list[float]] = {}
    for aid in agents:
        tel = run.telemetry[aid]
        for t, v in zip(tel.t, tel.solve_ms, strict=True):
            if math.isfinite(v):
                sums.setdefault(round(float(t), 6), []).append(float(v))
    return np.asarray([np.mean(v) for v in sums.values()], dtype=float)


__all__ = ["plot_cbf", "plot_solve_times", "plot_trajectories"]
