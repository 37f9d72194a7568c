"""The ``stlfleet`` command line: one subcommand per process kind."""

from __future__ import annotations

import functools
import inspect
import json
import logging
import math
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from stlfleet.protocol.messages import COMMAND_HOLD

if TYPE_CHECKING:
    from stlfleet.launcher.run import JoinInfo, Placement
    from stlfleet.planner.scenario import Scenario
    from stlfleet.protocol.transport import TransportOptions
    from stlfleet.robot_driver.deployment import Deployment

app = typer.Typer(
    help="stlfleet: coordinate a robot fleet under Signal Temporal Logic tasks, "
    "with a human in the loop.",
    no_args_is_help=True,
    add_completion=False,
)
console = Console(stderr=True, soft_wrap=True)  # messages with paths stay on one line


def _scenario_path(value: str) -> Path:
    """A scenario argument: a TOML file, or the name of a bundled scenario (``vineyard``)."""
    from stlfleet.scenarios import resolve

    try:
        return resolve(value)
    except FileNotFoundError as exc:
        raise typer.BadParameter(str(exc)) from None


SCENARIO_HELP = "Scenario TOML file, or a bundled scenario's name (see `stlfleet scenarios`)."


def _load(path: Path) -> Scenario:
    """The scenario at ``path``, loaded once per command; exit 2 naming the bad field."""
    from stlfleet.planner.scenario import ScenarioError, load_scenario

    try:
        return load_scenario(path)
    except ScenarioError as exc:
        console.print(f"[red]scenario error[/red] {exc}")
        raise typer.Exit(2) from exc


def _summary_table(summary: dict) -> Table:
    """The run's summary (the ``summary.json`` object) as a table: one row per agent (the
    rows of :func:`runlog.table.summary_table`), broken limits and hard violations in red."""
    from stlfleet.runlog.summary import RunSummary
    from stlfleet.runlog.table import summary_table

    run = RunSummary.from_json(summary, "summary")
    return summary_table(run).rich(f"{run.scenario} — {'PASS' if run.passed else 'FAIL'}")


def _progress(label: str, quiet: bool) -> Progress:
    """The progress bar of a run: ``label``, the scenario, steps done of all, time elapsed."""
    return Progress(
        TextColumn(f"[bold]{label}[/bold] {{task.description}}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("steps"),
        TimeElapsedColumn(),
        console=console,
        disable=quiet,
    )


def _print_summary(summary: dict) -> None:
    """The summary table and, when a hard constraint was broken, how often (in red)."""
    console.print(_summary_table(summary))
    n_viol = int(summary.get("hard_violations", 0))
    if n_viol:
        console.print(
            f"[bold red]{n_viol} step{'s' if n_viol != 1 else ''} broke a hard constraint"
            "[/bold red] (events.jsonl, kind hard_violation): the run does not pass"
        )


@app.command()
def simulate(
    scenario: Annotated[
        Path, typer.Argument(help=SCENARIO_HELP, parser=_scenario_path, metavar="SCENARIO")
    ],
    out: Annotated[
        Path, typer.Option("--out", "-o", help="Directory for the run artefacts.")
    ] = Path("runs/latest"),
    steps: Annotated[
        int | None,
        typer.Option(help="Stop after this many control steps (default: the whole scenario)."),
    ] = None,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress bar.")] = False,
    planner: Annotated[
        str,
        typer.Option(
            help="distributed (each agent its own P3) or centralized (one joint P3, Fig. 5).",
        ),
    ] = "distributed",
) -> None:
    """Run every agent, the human and the robots in one process (memory bus, no network).

    The agents are the same objects the distributed fleet runs, with the real M-value exchange
    and trajectory sharing. Writes trajectories.csv, tasks.json, events.jsonl and summary.json to
    --out, prints a summary table, and exits 1 if the run did not pass (a task missed, a
    distance limit crossed, or a step that broke a hard constraint).
    """
    from stlfleet.sim.inprocess import PLANNERS
    from stlfleet.sim.inprocess import simulate as run_sim

    if planner not in PLANNERS:
        raise typer.BadParameter(f"use one of {', '.join(PLANNERS)}", param_hint="--planner")
    sc = _load(scenario)
    if sc.open_ended and steps is None:
        console.print("[red]the scenario has no duration[/red]: give --steps to simulate it")
        raise typer.Exit(2)
    n = sc.steps if steps is None else steps
    with _progress("simulate", quiet) as bar:
        task = bar.add_task(sc.name, total=n)
        summary = run_sim(
            sc,
            out,
            steps=steps,
            progress=lambda k, _n: bar.update(task, completed=k),
            planner=planner,
        )
    _print_summary(summary)
    console.print(f"artefacts in {out}/ (trajectories.csv, tasks.json, events.jsonl, summary.json)")
    if not summary["pass"]:
        raise typer.Exit(1)


@app.command()
def check(
    scenario: Annotated[
        Path, typer.Argument(help=SCENARIO_HELP, parser=_scenario_path, metavar="SCENARIO")
    ],
) -> None:
    """Validate a scenario file and print what it contains."""
    sc = _load(scenario)
    info = {
        "name": sc.name,
        "duration_s": sc.duration,
        "arena_m": [sc.arena.width, sc.arena.height],
        "obstacles": len(sc.obstacles),
        "places": sorted(sc.places),
        "agents": {a.id: [t.describe() for t in a.tasks] for a in sc.agents},
        "commands": [f"t={c.t:g}: {c.text}" for c in sc.commands],
    }
    typer.echo(json.dumps(info, indent=1, ensure_ascii=False))


@app.command()
def scenarios(
    name: Annotated[
        str | None, typer.Argument(help="A bundled scenario to copy out (default: list them).")
    ] = None,
    dest: Annotated[
        Path | None,
        typer.Option("--copy", help="Write the bundled scenario NAME to this file for editing."),
    ] = None,
) -> None:
    """List the scenarios that ship with stlfleet, or copy one out to edit it.

    Every command that takes a scenario accepts a bundled name as well as a file:
    `stlfleet run vineyard`, or `stlfleet scenarios vineyard --copy site.toml` and then
    `stlfleet run site.toml`."""
    from stlfleet.scenarios import bundled, description

    texts = bundled()
    if name is None:
        table = Table(title="bundled scenarios")
        table.add_column("name")
        table.add_column("what")
        for stem, text in texts.items():
            table.add_row(stem, description(text))
        Console().print(table)
        return
    if name not in texts:
        console.print(f"[red]no bundled scenario {name!r}[/red] (bundled: {', '.join(texts)})")
        raise typer.Exit(2)
    if dest is None:
        typer.echo(texts[name], nl=False)
        return
    if dest.exists():
        console.print(f"[red]{dest} exists[/red]; not overwriting it")
        raise typer.Exit(2)
    dest.write_text(texts[name], encoding="utf-8")
    console.print(f"wrote {dest} (bundled scenario {name!r})")


@app.command()
def generate(
    agents: Annotated[int, typer.Option("--agents", "-n", help="Number of robots (at least 2).")],
    out: Annotated[Path, typer.Option("--out", "-o", help="The scenario file to write (.toml).")],
    seed: Annotated[int, typer.Option("--seed", "-s", help="Seed of the layout and tasks.")] = 0,
    force: Annotated[bool, typer.Option("--force", help="Overwrite OUT if it exists.")] = False,
    graph: Annotated[
        str,
        typer.Option(
            "--graph",
            help="Communication graph: radius (robots that can come near within the horizon "
            "are neighbours) or complete (every robot).",
        ),
    ] = "radius",
) -> None:
    """Write a generated vineyard scenario for N robots: an arena that grows with N, rows of
    poles, shelves beside them, per-robot tasks, a walking person and the two human commands.
    The same N, seed and graph give the same file; it is checked like `stlfleet check` before
    writing."""
    import tomllib

    from stlfleet.planner.generate import GenerateError
    from stlfleet.planner.generate import generate as build
    from stlfleet.planner.scenario import ScenarioError, parse_scenario
    from stlfleet.planner.validation import scenario_problems

    if agents < 2:
        console.print(f"[red]--agents must be at least 2, got {agents}[/red]")
        raise typer.Exit(2)
    if seed < 0:
        console.print(f"[red]--seed must be ≥ 0, got {seed}[/red]")
        raise typer.Exit(2)
    if out.suffix != ".toml":
        console.print(f"[red]--out must be a .toml file, got {str(out)!r}[/red]")
        raise typer.Exit(2)
    if out.is_dir():
        console.print(f"[red]--out {out} is a directory[/red]")
        raise typer.Exit(2)
    if not out.parent.is_dir():
        console.print(f"[red]--out {out}: no directory {out.parent}[/red]")
        raise typer.Exit(2)
    if out.exists() and not force:
        console.print(f"[red]{out} exists[/red]; not overwriting it (use --force)")
        raise typer.Exit(2)
    try:
        text = build(agents, seed, graph)
        sc = parse_scenario(tomllib.loads(text), str(out))
        problems = scenario_problems(sc)
        if problems:
            raise problems[0]
    except (GenerateError, ScenarioError, tomllib.TOMLDecodeError) as exc:
        console.print(
            f"[red]could not generate a valid scenario[/red] ({agents} agents, seed {seed}): {exc}"
        )
        raise typer.Exit(1) from exc
    try:
        out.write_text(text, encoding="utf-8")
    except OSError as exc:
        console.print(f"[red]cannot write {out}[/red]: {exc.strerror}")
        raise typer.Exit(2) from exc
    console.print(
        f"wrote {out}: {sc.name}, {sc.arena.width:g} × {sc.arena.height:g} m, "
        f"{len(sc.obstacles)} poles, {len(sc.places)} shelves, {len(sc.agents)} agents, "
        f"{sc.duration:g} s"
    )


# -- shared network options ----------------------------------------------------------------------

FleetOpt = Annotated[
    str,
    typer.Option(
        "--fleet", help="Key-expression prefix of the fleet (lets fleets share a network)."
    ),
]
ConnectOpt = Annotated[
    list[str] | None,
    typer.Option(
        "--connect", "-c", help="Zenoh endpoint to dial, e.g. tcp/192.168.1.10:7447 (repeatable)."
    ),
]
ListenOpt = Annotated[
    list[str] | None,
    typer.Option(
        "--listen", "-l", help="Zenoh endpoint to accept on, e.g. tcp/0.0.0.0:7447 (repeatable)."
    ),
]
NoMulticastOpt = Annotated[
    bool,
    typer.Option("--no-multicast", help="Disable UDP multicast scouting (use explicit endpoints)."),
]
ZenohConfigOpt = Annotated[
    Path | None,
    typer.Option("--zenoh-config", help="Zenoh JSON5 config file, applied before the flags."),
]
LeaseOpt = Annotated[
    int,
    typer.Option("--lease-ms", help="Link lease in ms: a silent peer is dropped after this long."),
]
ZenohModeOpt = Annotated[
    str,
    typer.Option(
        "--zenoh-mode",
        help="Zenoh mode: peer (default), or client of the one endpoint it dials, "
        "which then routes all its traffic.",
    ),
]
SecureOpt = Annotated[
    Path | None,
    typer.Option(
        "--secure",
        help="Secure profile: TLS with mutual authentication and access control by role, "
        "with the certificates in DIR (from `stlfleet certs`). Endpoints must be tls/.",
        metavar="DIR",
    ),
]


@dataclass(frozen=True)
class Network:
    """The network options every process command shares (added by :func:`network_options`)."""

    fleet: str = "stlfleet"
    connect: list[str] | None = None
    listen: list[str] | None = None
    no_multicast: bool = False
    zenoh_config: Path | None = None
    lease_ms: int = 2000
    secure: Path | None = None

    def transport(self, role: str, mode: str = "peer") -> TransportOptions:
        """The options as the transport takes them; exit 2 on a bad one. With ``secure`` the
        process joins as ``role`` (its certificate's common name)."""
        from stlfleet.protocol.security import SecureProfile
        from stlfleet.protocol.transport import TransportOptions

        try:
            return TransportOptions(
                connect=tuple(self.connect or ()),
                listen=tuple(self.listen or ()),
                config_file=str(self.zenoh_config) if self.zenoh_config else None,
                multicast_scouting=not self.no_multicast,
                lease_ms=self.lease_ms,
                mode=mode,
                secure=SecureProfile.load(self.secure, role, self.fleet) if self.secure else None,
            )
        except ValueError as exc:
            console.print(f"[red]network option error[/red] {exc}")
            raise typer.Exit(2) from exc


_NETWORK_OPTIONS = (
    ("fleet", FleetOpt),
    ("connect", ConnectOpt),
    ("listen", ListenOpt),
    ("no_multicast", NoMulticastOpt),
    ("zenoh_config", ZenohConfigOpt),
    ("lease_ms", LeaseOpt),
    ("secure", SecureOpt),
)


def network_options(command: Callable[..., None]) -> Callable[..., None]:
    """Give a process command the shared network options (--fleet, --connect, --listen,
    --no-multicast, --zenoh-config, --lease-ms, --secure) in place of its ``net`` parameter,
    which then receives them as one :class:`Network`."""
    sig = inspect.signature(command, eval_str=True)
    defaults = Network()
    params: list[inspect.Parameter] = []
    for p in sig.parameters.values():
        if p.name != "net":
            params.append(p.replace(kind=inspect.Parameter.KEYWORD_ONLY))
            continue
        for name, annotation in _NETWORK_OPTIONS:
            params.append(
                inspect.Parameter(
                    name,
                    inspect.Parameter.KEYWORD_ONLY,
                    default=getattr(defaults, name),
                    annotation=annotation,
                )
            )

    @functools.wraps(command)
    def wrapper(**kwargs: Any) -> None:
        net = Network(**{name: kwargs.pop(name) for name, _ in _NETWORK_OPTIONS})
        command(net=net, **kwargs)

    wrapper.__signature__ = sig.replace(parameters=params)  # type: ignore[attr-defined]
    wrapper.__annotations__ = {p.name: p.annotation for p in params} | {"return": None}
    del wrapper.__wrapped__  # typer reads the signature above, not the command's own
    return wrapper


DeploymentOpt = Annotated[
    Path | None,
    typer.Option(help="Deployment TOML: each robot's driver, Zenoh keys and limits."),
]


def _deployment(path: Path, sc: Scenario) -> Deployment:
    """The deployment file at ``path`` for ``sc``; exit 2 naming the bad field."""
    from stlfleet.planner.scenario import ScenarioError
    from stlfleet.robot_driver.deployment import load_deployment

    try:
        return load_deployment(path, sc)
    except ScenarioError as exc:
        console.print(f"[red]deployment error[/red] {exc}")
        raise typer.Exit(2) from exc


ScenarioOpt = Annotated[
    Path,
    typer.Option("--scenario", "-s", help=SCENARIO_HELP, parser=_scenario_path, metavar="SCENARIO"),
]


@app.command()
@network_options
def agent(
    id: Annotated[int, typer.Option("--id", help="Agent id in the scenario.")],
    scenario: ScenarioOpt,
    net: Network = Network(),
    zenoh_mode: ZenohModeOpt = "peer",
    prepare: Annotated[
        bool,
        typer.Option(
            "--prepare/--no-prepare",
            help="Build the NMPC's solver instances before joining, so that no real-time step "
            "waits for a build (about 1 s); a lockstep fleet waits for every agent anyway.",
        ),
    ] = True,
) -> None:
    """Run one robot: presence token, M-value and plan exchange with its neighbours, NMPC, cmd_vel.

    Follows the fleet clock (<fleet>/clock) published by `stlfleet sim`; poses come from
    `stlfleet gateway`. Start one per robot, on its own machine or not.
    """
    from stlfleet.agents.process import agent_main

    sc = _load(scenario)
    raise typer.Exit(
        agent_main(
            sc,
            id,
            net.transport(f"agent{id}", zenoh_mode),
            fleet=net.fleet,
            prepare=prepare,
        )
    )


@app.command()
@network_options
def sim(
    scenario: ScenarioOpt,
    mode: Annotated[
        str, typer.Option(help="lockstep (waits for every live agent each step) or realtime.")
    ] = "lockstep",
    steps: Annotated[
        int | None, typer.Option(help="Steps to run (default: the scenario's duration).")
    ] = None,
    noise: Annotated[
        float, typer.Option(help="Std of the position noise of mocap poses (m).")
    ] = 0.0,
    dropout: Annotated[
        float, typer.Option(help="Probability that a mocap sample is untracked.")
    ] = 0.0,
    latency: Annotated[float, typer.Option(help="Mocap latency (s).")] = 0.0,
    mocap_rate: Annotated[
        float | None, typer.Option(help="Mocap rate in Hz (default 1/Δt).")
    ] = None,
    seed: Annotated[int, typer.Option(help="Seed of the noise and dropouts.")] = 0,
    wait_agents: Annotated[
        float, typer.Option(help="Wait this long (s) for every scenario agent before starting.")
    ] = 30.0,
    wait_gateway: Annotated[
        float,
        typer.Option(help="Wait this long (s) for a gateway to listen to the raw poses (0: no)."),
    ] = 0.0,
    step_timeout: Annotated[
        float, typer.Option(help="Lockstep: give up on a late agent's command after this long (s).")
    ] = 10.0,
    command_timeout: Annotated[
        float,
        typer.Option(
            help="Stop a robot whose last command is older than this (s of mission time from "
            "the step it was computed for; 1.5 steps at 10 Hz)."
        ),
    ] = COMMAND_HOLD,
    max_speed: Annotated[
        float,
        typer.Option(
            help="Lockstep: run mission time at most this many times as fast as real time "
            "(default: as fast as the agents answer)."
        ),
    ] = math.inf,
    deployment: DeploymentOpt = None,
    net: Network = Network(),
) -> None:
    """Emulate the robots (eq. 37) and the human: integrate cmd_vel, publish mocap poses, clock."""
    from stlfleet.sim.process import sim_main

    sc = _load(scenario)
    if mode not in ("lockstep", "realtime"):
        console.print(f"[red]--mode must be lockstep or realtime, not {mode!r}[/red]")
        raise typer.Exit(2)
    robots = _deployment(deployment, sc).by_driver("ros2") if deployment else ()
    if robots and mode != "realtime":
        console.print("[red]robots on the ros2 driver (--deployment) need --mode realtime[/red]")
        raise typer.Exit(2)
    raise typer.Exit(
        sim_main(
            sc,
            fleet=net.fleet,
            transport=net.transport("sim"),
            mode=mode,
            steps=steps,
            mocap_rate=mocap_rate,
            noise_std=noise,
            dropout=dropout,
            latency=latency,
            seed=seed,
            wait_agents=wait_agents,
            wait_gateway=wait_gateway,
            step_timeout=step_timeout,
            command_timeout=command_timeout,
            max_speed=max_speed,
            twist_keys={r.agent: r.cmd_vel_key for r in robots},
        )
    )


@app.command()
@network_options
def driver(
    id: Annotated[int, typer.Option("--id", help="Agent id of the robot in the scenario.")],
    scenario: ScenarioOpt,
    kind: Annotated[
        str, typer.Option(help="ros2: geometry_msgs/msg/Twist CDR on the robot's Zenoh key.")
    ] = "ros2",
    deployment: DeploymentOpt = None,
    net: Network = Network(),
) -> None:
    """Drive one ROS 2 robot from its agent's commands (geometry_msgs/msg/Twist CDR).

    At the control rate it sends the agent's cmd_vel, clipped to the robot's limits, or zero when
    the command or the robot's pose is stale or the agent is gone; zero on shutdown. Keys and
    limits come from --deployment (default: robot<ID>/cmd_vel and the scenario's limits).
    """
    from stlfleet.robot_driver.deployment import all_ros2
    from stlfleet.robot_driver.process import driver_main

    sc = _load(scenario)
    dep = _deployment(deployment, sc) if deployment else all_ros2(sc)
    transport = net.transport(f"robot{id}")
    try:
        code = driver_main(sc, id, dep, kind=kind, fleet=net.fleet, transport=transport)
    except (ValueError, KeyError) as exc:
        console.print(f"[red]driver error[/red] {exc}")
        raise typer.Exit(2) from exc
    raise typer.Exit(code)


@app.command()
@network_options
def gateway(
    scenario: ScenarioOpt,
    source: Annotated[
        str, typer.Option(help="Where poses come from: sim, qualisys, natnet, ros2 or replay.")
    ] = "sim",
    qtm_host: Annotated[
        str, typer.Option(help="Qualisys QTM host (source qualisys).")
    ] = "127.0.0.1",
    qtm_port: Annotated[int, typer.Option(help="QTM real-time port.")] = 22223,
    qtm_frequency: Annotated[float, typer.Option(help="6D stream rate asked of QTM (Hz).")] = 100.0,
    natnet_host: Annotated[
        str, typer.Option(help="OptiTrack Motive host (source natnet, unicast).")
    ] = "127.0.0.1",
    natnet_port: Annotated[int, typer.Option(help="Motive's NatNet command port.")] = 1510,
    natnet_local: Annotated[
        str, typer.Option(help="Local address NatNet frames are received on.")
    ] = "127.0.0.1",
    deployment: DeploymentOpt = None,
    replay_file: Annotated[
        Path | None, typer.Option(help="trajectories.csv to play (source replay).")
    ] = None,
    speed: Annotated[float, typer.Option(help="Replay speed factor.")] = 1.0,
    loop: Annotated[bool, typer.Option(help="Replay in a loop.")] = False,
    body_map: Annotated[
        list[str] | None, typer.Option("--map", help="MOCAP=FLEET body name (repeatable).")
    ] = None,
    max_age: Annotated[float, typer.Option(help="Drop samples older than this (s).")] = 0.5,
    max_speed: Annotated[float, typer.Option(help="Drop jumps faster than this (m/s).")] = 3.0,
    rate_limit: Annotated[
        float | None, typer.Option(help="Publish at most this rate per body (Hz).")
    ] = None,
    frozen_after: Annotated[
        float | None,
        typer.Option(
            help="Drop a body's poses after this long bit-identical (s; a frozen tracker)."
        ),
    ] = None,
    fault: Annotated[
        list[str] | None,
        typer.Option(
            "--fault", help="Spoil the feed on purpose: BODY:dropout|nan|jump|frozen:START:END."
        ),
    ] = None,
    net: Network = Network(),
) -> None:
    """Feed validated poses to the fleet: the only way poses reach agents.

    Maps mocap bodies to fleet bodies, drops untracked, non-finite, out-of-arena, stale and
    jumping samples (counted by reason), converts rotations to headings and publishes
    <fleet>/pose/<body>. The ros2 source reads each robot's pose_key of --deployment.
    """
    # long: typer declares every option in the signature
    from stlfleet.mocap_gateway.gateway import FeedOptions, gateway_main
    from stlfleet.mocap_gateway.ros2 import PoseTopic

    sc = _load(scenario)
    transport = net.transport("gateway")
    robots = _deployment(deployment, sc).robots if deployment else ()
    poses = tuple(
        PoseTopic(r.pose_key, f"agent{r.agent}", r.pose_type) for r in robots if r.pose_key
    )
    try:
        code = gateway_main(
            sc,
            source,
            fleet=net.fleet,
            transport=transport,
            feed_options=FeedOptions(
                qtm_host=qtm_host,
                qtm_port=qtm_port,
                qtm_frequency=qtm_frequency,
                replay_file=replay_file,
                speed=speed,
                loop=loop,
                ros2_poses=poses,
                natnet_host=natnet_host,
                natnet_command_port=natnet_port,
                natnet_local=natnet_local,
            ),
            body_map=body_map,
            max_age=max_age,
            max_speed=max_speed,
            rate_limit=rate_limit,
            frozen_after=frozen_after,
            faults=fault or (),
        )
    except ValueError as exc:
        console.print(f"[red]gateway error[/red] {exc}")
        raise typer.Exit(2) from exc
    raise typer.Exit(code)


@app.command()
@network_options
def view(
    scenario: ScenarioOpt,
    spawn: Annotated[bool, typer.Option("--spawn", help="Open a native Rerun viewer.")] = False,
    serve: Annotated[
        bool,
        typer.Option("--serve", help="Serve the stream over gRPC for `rerun <url>` or a browser."),
    ] = False,
    save: Annotated[
        Path | None, typer.Option("--save", help="Write the stream to FILE.rrd.")
    ] = None,
    grpc_port: Annotated[int, typer.Option(help="gRPC port of --serve.")] = 9876,
    net: Network = Network(),
) -> None:
    """Watch the fleet in Rerun: map, robots, plans, tunnels, CBFs (Fig. 4), M-values, slacks,
    solve times, commands and allocations, on mission and wall-clock timelines."""
    from stlfleet.viewer.live import view_main

    sc = _load(scenario)
    raise typer.Exit(
        view_main(
            sc,
            fleet=net.fleet,
            transport=net.transport("viewer"),
            spawn=spawn,
            serve=serve,
            save=str(save) if save else None,
            grpc_port=grpc_port,
        )
    )


@app.command(name="console")
@network_options
def console_cmd(
    scenario: ScenarioOpt,
    script: Annotated[
        Path | None, typer.Option("--script", help="File of 'at T: command' lines (script mode).")
    ] = None,
    from_scenario: Annotated[
        bool, typer.Option("--from-scenario", help="Send the scenario's scripted commands.")
    ] = False,
    stdin: Annotated[
        bool, typer.Option("--stdin", help="Read commands from standard input (for piping).")
    ] = False,
    ack_timeout: Annotated[
        float, typer.Option(help="Warn when an agent has not answered a command after this (s).")
    ] = 3.0,
    history: Annotated[
        Path | None, typer.Option(help="History file of the interactive console.")
    ] = None,
    mission_end: Annotated[
        float | None,
        typer.Option(
            help="Mission time (s) the mission ends at: a task ending later is refused "
            "(default: the scenario's duration; inf: open-ended)."
        ),
    ] = None,
    net: Network = Network(),
) -> None:
    """Steer the fleet with text commands ("agent 1 and 2 go to my position now").

    Interactive by default: tab completion of the command grammar, an echo of the STL tasks each
    command becomes (windows in mission time) before it is sent, the agents' acknowledgements
    and allocations, and `status`, `tasks AGENT`, `help`, `quit`. With --stdin it reads commands
    from standard input; with --script FILE or --from-scenario it sends timed commands.
    """
    import threading

    from stlfleet.protocol.keys import Keys
    from stlfleet.protocol.transport import ZenohBus
    from stlfleet.runtime import stop_on_signals

    sc = _load(scenario)
    transport = net.transport("console")
    if script is not None and from_scenario:
        console.print("[red]give at most one of --script FILE or --from-scenario[/red]")
        raise typer.Exit(2)
    if script is None and not from_scenario:
        from stlfleet.human_console.repl import console_main

        try:
            code = console_main(
                sc,
                fleet=net.fleet,
                transport=transport,
                stdin_mode=stdin,
                ack_timeout=ack_timeout,
                history_path=history,
                mission_end=mission_end,
            )
        except ValueError as exc:  # a bad --ack-timeout, refused before anything is opened
            console.print(f"[red]console error[/red] {exc}")
            raise typer.Exit(2) from exc
        raise typer.Exit(code)
    from stlfleet.human_console.script import ScriptError, parse_script, run_script, scenario_script

    try:
        cmds = parse_script(script.read_text().splitlines(), sc) if script else scenario_script(sc)
    except (OSError, ScriptError) as exc:
        console.print(f"[red]script error[/red] {exc}")
        raise typer.Exit(2) from exc
    stop = threading.Event()
    with stop_on_signals(stop, name="console"), ZenohBus(transport) as bus:
        code = run_script(cmds, bus, Keys(net.fleet), stop)
    raise typer.Exit(code)


@app.command()
@network_options
def stop(
    resume: Annotated[
        bool, typer.Option("--resume", help="Let the robots go on after a stop.")
    ] = False,
    wait: Annotated[
        float, typer.Option(help="Wait this long (s) for the agents, and for them to obey.")
    ] = 5.0,
    net: Network = Network(),
) -> None:
    """Stop every robot of a running fleet now (zero command, plans held), or --resume.

    The one command that bypasses allocation, the same as the console's `stop` / `resume`.
    Exits 0 once every live agent's steps show it obeys, 1 if one did not within --wait s or
    no agent is live (then nothing is sent). Secure: joins with the console's certificate.
    """
    from stlfleet.human_console.stop import stop_main

    transport = net.transport("console")
    raise typer.Exit(
        stop_main(fleet=net.fleet, transport=transport, resume=resume, wait=wait, out=typer.echo)
    )


@app.command()
@network_options
def clock(
    scenario: ScenarioOpt,
    steps: Annotated[
        int | None, typer.Option(help="Ticks to publish (default: the scenario's duration).")
    ] = None,
    open_ended: Annotated[
        bool, typer.Option("--open-ended", help="Run until stopped (Ctrl-C), not for --steps.")
    ] = False,
    wait_agents: Annotated[
        float, typer.Option(help="Wait this long (s) for every scenario agent before step 0.")
    ] = 30.0,
    net: Network = Network(),
) -> None:
    """Publish the fleet clock in real time (<fleet>/clock) when no simulator runs: real robots.

    Ticks every Δt of the scenario from a fixed start (no drift; late ticks are skipped, not
    bunched), then announces the end of the mission (also on Ctrl-C or SIGTERM). Secure: joins
    as role driver, which may publish the clock.
    """
    from stlfleet.sim.clock import clock_main

    sc = _load(scenario)
    if steps is not None and open_ended:
        console.print("[red]give at most one of --steps N or --open-ended[/red]")
        raise typer.Exit(2)
    raise typer.Exit(
        clock_main(
            sc,
            fleet=net.fleet,
            transport=net.transport("driver"),
            steps=steps,
            open_ended=open_ended,
            wait_agents=wait_agents,
        )
    )


@app.command()
def run(
    scenario: Annotated[
        Path, typer.Argument(help=SCENARIO_HELP, parser=_scenario_path, metavar="SCENARIO")
    ],
    out: Annotated[
        Path, typer.Option("--out", "-o", help="Directory for the run artefacts and logs.")
    ] = Path("runs/latest"),
    realtime: Annotated[
        bool, typer.Option("--realtime", help="Run in real time instead of lockstep.")
    ] = False,
    steps: Annotated[int | None, typer.Option(help="Stop after this many steps.")] = None,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress bar.")] = False,
    hub_ip: Annotated[
        str, typer.Option(help="Address the launcher listens on; every process dials it.")
    ] = "127.0.0.1",
    live_view: Annotated[
        bool, typer.Option("--view", help="Also open a live Rerun viewer.")
    ] = False,
    record: Annotated[
        bool, typer.Option("--record/--no-record", help="Record OUT/run.rrd for Rerun.")
    ] = True,
    place: Annotated[
        list[str] | None,
        typer.Option(
            help="Run a process in a Linux network namespace: NAME=NETNS:IP, e.g. "
            "agent1=host-a:10.0.0.11 (repeatable; NAME is agentN, sim, gateway or console)."
        ),
    ] = None,
    secure: SecureOpt = None,
    deployment: DeploymentOpt = None,
    fleet: Annotated[
        str | None, typer.Option(help="Fleet prefix (default: a new one per run, printed).")
    ] = None,
    port: Annotated[
        int | None, typer.Option(help="Port the launcher listens on (default: a free one).")
    ] = None,
    with_console: Annotated[
        bool,
        typer.Option(
            "--console",
            help="The interactive console in the foreground; progress goes to OUT/logs/run.log.",
        ),
    ] = False,
    scripted: Annotated[
        bool | None,
        typer.Option(
            "--scripted/--no-scripted",
            help="Send the scenario's scripted commands (default: yes, but not with --console).",
        ),
    ] = None,
    open_ended: Annotated[
        bool,
        typer.Option(
            "--open-ended",
            help="With --realtime: run until ended (Ctrl-C, or quit in --console), not for the "
            "scenario's duration.",
        ),
    ] = False,
) -> None:
    """Run the whole fleet as separate processes over Zenoh on this machine.

    Starts sim, gateway, one process per agent and the scripted commands, and records the same
    artefacts as `simulate` plus every process's log. Prints how to join the running fleet: the
    `stlfleet console` / `view` / `stop` command lines with its prefix and endpoint. With
    --console the interactive console takes the terminal (quit ends the mission). With --secure
    DIR every process (and the launcher's recorder) joins with its own certificate over TLS,
    under the access rules.

    Exits 1 if the run did not pass (as for `simulate`, or a process that failed).
    """
    # long: typer declares each of the run's options in the signature, one per flag
    import threading

    from stlfleet.launcher.run import run_fleet
    from stlfleet.runtime import stop_on_signals

    if with_console and not sys.stdin.isatty():
        console.print(
            "[red]--console needs a terminal[/red]; to pipe commands join the run with "
            "`stlfleet console --stdin` (its command line is printed at start)"
        )
        raise typer.Exit(2)
    if fleet is not None:
        _check_fleet(fleet)
    sc = _load(scenario)
    if secure is not None:
        _check_secure_dir(secure, sc, _deployment(deployment, sc) if deployment else None)
    if deployment is not None and _deployment(deployment, sc).by_driver("ros2") and not realtime:
        console.print("[red]robots on the ros2 driver (--deployment) need --realtime[/red]")
        raise typer.Exit(2)
    if open_ended or sc.open_ended:  # asked for, or a scenario without a duration
        scenario = _open_ended(scenario, sc, out, realtime, steps)
        sc, open_ended = _load(scenario), True
    n = sc.steps if steps is None else steps
    stop = threading.Event()
    kwargs = dict(
        open_ended=open_ended,
        hub_ip=hub_ip,
        placements=_placements(place or []),
        realtime=realtime,
        record=record,
        live_view=live_view,
        steps=steps,
        fleet=fleet,
        hub_port=port,
        scripted=(not with_console) if scripted is None else scripted,
        secure=secure,
        deployment=deployment,
    )
    if with_console:
        from stlfleet.launcher.live import run_with_console

        with stop_on_signals(stop, name="run"):
            summary = run_with_console(scenario, sc, out, on_ready=_print_join, stop=stop, **kwargs)
    else:
        with _progress("run", quiet) as bar, stop_on_signals(stop, name="run"):
            task = bar.add_task(sc.name, total=None if open_ended else n)
            summary = run_fleet(
                scenario,
                sc,
                out,
                stop=stop,
                on_ready=_print_join,
                progress=lambda k, _n: bar.update(task, completed=k),
                **kwargs,  # type: ignore[arg-type]
            )
    _print_summary(summary)
    if summary.get("failure"):
        console.print(f"[red]{summary['failure']}[/red]")
    console.print(f"artefacts and logs in {out}/")
    if not summary["pass"]:
        raise typer.Exit(1)


def _check_secure_dir(directory: Path, sc: Scenario, deployment: Deployment | None) -> None:
    """Exit 2 unless ``directory`` has a certificate for every process of a run of ``sc`` (and
    of ``deployment``'s ROS 2 drivers, with the same robot keys in its access rules)."""
    from stlfleet.protocol.security import FIXED_ROLES, SecureProfile, SecurityError, agent_role

    robots = deployment.robot_keys() if deployment is not None else ()
    try:
        roles = (*FIXED_ROLES, *(agent_role(a.id) for a in sc.agents))
        profile = None
        for role in (*roles, *(f"robot{r.agent}" for r in robots)):
            profile = SecureProfile.load(directory, role)
        if profile is not None and robots and set(robots) != set(profile.robots):
            raise SecurityError(
                f"secure profile: {directory} was made for other robot keys than the "
                f"deployment's ({', '.join(k for r in robots for k in r.key_exprs())}); "
                f"regenerate it with `stlfleet certs ... --deployment`"
            )
    except SecurityError as exc:
        console.print(f"[red]network option error[/red] {exc}")
        raise typer.Exit(2) from exc


@app.command()
def certs(
    directory: Annotated[
        Path, typer.Argument(help="Directory to write the certificates to (new or empty).")
    ],
    fleet: Annotated[
        str, typer.Option("--fleet", help="Name of the fleet (the CA's and certificates' O=).")
    ],
    agents: Annotated[
        int | None, typer.Option("--agents", "-n", help="Certificates for agents 1..N.")
    ] = None,
    scenario: Annotated[
        Path | None,
        typer.Option(
            "--scenario",
            "-s",
            help="Certificates for this scenario's agent ids. " + SCENARIO_HELP,
            parser=_scenario_path,
            metavar="SCENARIO",
        ),
    ] = None,
    deployment: Annotated[
        Path | None,
        typer.Option(
            help="Deployment TOML of the scenario (needs --scenario): adds robot<id> for each "
            "ROS 2 robot's driver and bridge for the ROS 2 side, and lets them use the robots' "
            "keys (cmd_vel_key, pose_key)."
        ),
    ] = None,
    days: Annotated[int, typer.Option(help="Validity of every certificate (days).")] = 365,
    force: Annotated[
        bool, typer.Option("--force", help="Replace the certificates DIR already holds.")
    ] = False,
) -> None:
    """Generate a fleet CA and one certificate per process for the secure profile (--secure).

    Writes ca.pem, ca.key, ROLE.pem and ROLE.key for console, gateway, sim, driver, viewer,
    launcher and agent<id> (the common name is the role the access rules check), and fleet.json.
    With --deployment also robot<id> (`stlfleet driver --id ID`) and bridge (the ROS 2 side,
    e.g. zenoh-bridge-ros2dds). Keys are readable by their owner only. Give each machine
    fleet.json, ca.pem and the ROLE.pem/ROLE.key of the processes it runs; keep ca.key off the
    robots."""
    from stlfleet.protocol.certs import write_fleet_certs
    from stlfleet.protocol.security import SecurityError

    if (agents is None) == (scenario is None):
        console.print("[red]give exactly one of --agents N or --scenario SCENARIO[/red]")
        raise typer.Exit(2)
    if agents is not None and agents < 1:
        console.print(f"[red]--agents must be at least 1, got {agents}[/red]")
        raise typer.Exit(2)
    if deployment is not None and scenario is None:
        console.print("[red]--deployment needs --scenario (the deployment is of a scenario)[/red]")
        raise typer.Exit(2)
    sc = _load(scenario) if scenario is not None else None
    ids = list(range(1, agents + 1)) if sc is None else [a.id for a in sc.agents]
    robots = _deployment(deployment, sc).robot_keys() if deployment and sc else ()
    try:
        written = write_fleet_certs(directory, fleet, ids, robots=robots, days=days, force=force)
    except (SecurityError, OSError) as exc:
        console.print(f"[red]certs error[/red] {exc}")
        raise typer.Exit(2) from exc
    console.print(
        f"wrote {len(written)} files to {directory}/: CA and certificates of fleet {fleet!r} "
        f"for agents {', '.join(map(str, ids))}"
        + (f" and ROS 2 robots {', '.join(str(r.agent) for r in robots)}" if robots else "")
        + f"; use them with --secure {directory}"
    )


def _check_fleet(fleet: str) -> None:
    """Exit 2 naming the problem when ``fleet`` is not a valid key prefix."""
    from stlfleet.protocol.keys import Keys

    try:
        Keys(fleet)
    except ValueError as exc:
        console.print(f"[red]--fleet[/red] {exc}", markup=True, highlight=False)
        raise typer.Exit(2) from exc


def _open_ended(scenario: Path, sc: Scenario, out: Path, realtime: bool, steps: int | None) -> Path:
    """The scenario of an open-ended run (a copy with a day's duration unless it has none);
    exit 2 unless it runs in real time without --steps."""
    from stlfleet.launcher.run import open_ended_scenario

    if not realtime or steps is not None:
        why = "has no duration" if sc.open_ended else "is asked for (--open-ended)"
        console.print(f"[red]an open-ended mission needs --realtime and no --steps[/red]: {why}")
        raise typer.Exit(2)
    if sc.open_ended:
        return scenario
    try:
        return open_ended_scenario(scenario, out)
    except (OSError, ValueError) as exc:
        console.print(f"[red]scenario error[/red] {exc}")
        raise typer.Exit(2) from exc


def _print_join(info: JoinInfo) -> None:
    """How to join the running fleet, as ready command lines."""
    lines = "\n".join(f"  {cmd}" for cmd in info.commands().values())
    # one line per command, never folded, so each can be copied as it stands
    text = f"fleet {info.fleet} at {info.endpoint}; join it with:\n{lines}"
    console.print(text, soft_wrap=True, markup=False, highlight=False)


def _placements(specs: list[str]) -> dict[str, Placement]:
    """``--place NAME=NETNS:IP`` options as the launcher's placements; exit 2 on a bad one."""
    from stlfleet.launcher.run import Placement

    try:
        return dict(Placement.parse(spec) for spec in specs)
    except ValueError as exc:
        console.print(f"[red]{exc}[/red]")
        raise typer.Exit(2) from exc


@app.command()
def report(
    run_dir: Annotated[
        Path, typer.Argument(help="A run's artefact directory (from run or simulate).")
    ],
    scenario: Annotated[
        Path | None,
        typer.Option("--scenario", "-s", help="Scenario file (default: DIR/scenario.toml)."),
    ] = None,
    out: Annotated[
        Path | None, typer.Option("--out", "-o", help="Report directory (default DIR/report).")
    ] = None,
) -> None:
    """Turn run artefacts into a report: tasks met with their robustness, closest approaches,
    allocation decisions, solver health, and PNG plots of the trajectories and CBFs (Fig. 4)."""
    from stlfleet.report import report_main

    raise typer.Exit(report_main(run_dir, scenario_path=scenario, out=out))


def main() -> None:
    logging.basicConfig(
        level=logging.INFO,
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
        stream=sys.stderr,
    )
    from stlfleet.runtime import stop_with_parent

    stop_with_parent()
    app()


if __name__ == "__main__":
    main()
