"""``cf plan``: order the jobs, generate minimum-snap pieces, check them, write plan.json."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import click
import numpy as np
from rich.console import Console
from rich.table import Table

from groundstation.cli.errors import InputError, SafetyRefusal
from groundstation.missionfile import MissionFileError, load_mission, load_waypoints
from trajectories.geometry import Box
from trajectories.limits import Limits
from trajectories.mission import Mission

stderr = Console(stderr=True)


def _parse_origin(text: str | None) -> tuple[float, float, float] | None:
    if text is None:
        return None
    try:
        lat, lon, alt = (float(v) for v in text.split(","))
    except ValueError as exc:
        raise click.BadParameter("expected LAT,LON,ALT in degrees and metres") from exc
    return (lat, lon, alt)


def mission_from_waypoints(path: str, origin, drones: int) -> Mission:
    """A mission for a bare waypoint file: default limits, an arena around the points."""
    jobs = load_waypoints(path, origin=origin)
    points = np.array([j.position for j in jobs])
    starts = np.array([[0.5 * i, 0.0, 0.0] for i in range(drones)])
    lo = np.minimum(points.min(axis=0), starts.min(axis=0)) - 1.0
    hi = np.maximum(points.max(axis=0), starts.max(axis=0)) + 1.0
    lo[2] = 0.0
    return Mission(arena=Box(lo, hi), limits=Limits(), jobs=tuple(jobs), starts=starts,
                   name=Path(path).stem)


def load_any_mission(mission_path: str | None, waypoints: str | None, origin: str | None,
                     drones: int | None) -> Mission:
    """mission.toml (optionally with its jobs replaced by a waypoint file) or a bare file."""
    try:
        if mission_path is not None:
            return load_mission(mission_path, waypoints=waypoints, origin=_parse_origin(origin))
        if waypoints is None:
            raise InputError("give a MISSION.toml or --waypoints FILE")
        return mission_from_waypoints(waypoints, _parse_origin(origin), drones or 1)
    except (MissionFileError, ValueError) as exc:
        raise InputError(str(exc)) from exc


def make_plan(mission: Mission, seed: int):
    """Run the planner; impossible problems (job in an obstacle, no path) are input errors."""
    from trajectories.ordering import OrderingError

    from trajectories.planner import plan_mission

    try:
        return plan_mission(mission, seed=seed)
    except OrderingError as exc:
        raise InputError(f"cannot order the jobs: {exc}") from exc


def plan_table(plan) -> Table:
    table = Table(title=f"plan: {plan.mission.name}", title_style="bold")
    for col in ("drone", "order", "length m", "duration s", "delay s", "speed m/s",
                "accel m/s²", "thrust N", "rate rad/s", "tilt °", "format", "bytes", "ok"):
        table.add_column(col, justify="left" if col in ("drone", "order", "format") else "right")
    for d in plan.drones:
        peaks = d.feasibility.peaks
        order = " ".join(str(i) for i in d.order)
        table.add_row(
            d.name, order if len(order) < 40 else order[:37] + "...",
            f"{d.path_length:.2f}", f"{d.duration:.2f}", f"{d.departure_delay:.1f}",
            f"{peaks.get('speed', 0):.2f}", f"{peaks.get('acceleration', 0):.2f}",
            f"{peaks.get('thrust', 0):.3f}", f"{peaks.get('body_rate', 0):.2f}",
            f"{peaks.get('tilt_deg', 0):.1f}", str(d.packing.get("format")),
            str(d.packing.get("bytes", "-")),
            "[green]yes[/]" if d.feasibility.ok else "[red]NO[/]",
        )
    return table


def report_violations(plan, console: Console = stderr, most: int = 12) -> None:
    violations = plan.violations
    for v in violations[:most]:
        console.print(f"[red]✗[/] {v.describe()}")
    if len(violations) > most:
        console.print(f"  … and {len(violations) - most} more")


@click.command("plan")
@click.argument("mission_path", metavar="MISSION.toml", required=False,
                type=click.Path(dir_okay=False))
@click.option("--waypoints", type=click.Path(dir_okay=False),
              help="Jobs from a CSV (x,y,z[,yaw][,priority][,dwell]), QGC WPL 110 "
                   ".waypoints or QGC .plan file (replaces the mission's waypoints).")
@click.option("--origin", metavar="LAT,LON,ALT",
              help="Geodetic origin of the world frame for geodetic waypoints.")
@click.option("--drones", type=click.IntRange(1, 64),
              help="Number of drones when planning a bare waypoint file.")
@click.option("-o", "--output", default="plan.json", show_default=True,
              type=click.Path(dir_okay=False), help="Where to write the plan.")
@click.option("--seed", default=0, show_default=True, help="Seed of the ordering heuristic.")
@click.option("--force", is_flag=True, help="Write the plan even if it violates the limits.")
@click.option("--json", "as_json", is_flag=True, help="Print the plan as JSON on stdout.")
def command(mission_path, waypoints, origin, drones, output, seed, force, as_json) -> None:
    """Plan a mission: visiting order, minimum-snap trajectories, feasibility.

    \b
    Examples:
      cf plan examples/single_drone.toml -o plan.json
      cf plan examples/four_drones.toml --json > plan.json
      cf plan --waypoints jobs.csv --drones 2

    Refuses (exit 3) a plan that breaks a limit of the mission's [limits]
    table; --force writes it anyway.  Input errors exit 2.
    """
    mission = load_any_mission(mission_path, waypoints, origin, drones)
    with stderr.status(f"planning {len(mission.jobs)} jobs for {mission.drone_count} drone(s)"):
        plan = make_plan(mission, seed)
    document = plan.to_json(mission_path or waypoints or "")
    stderr.print(plan_table(plan))
    if as_json:
        json.dump(document, sys.stdout, indent=1)
        sys.stdout.write("\n")
    if not plan.ok:
        report_violations(plan)
        if not force:
            raise SafetyRefusal(
                "plan refused: it breaks the limits above. Relax [limits], move the jobs, "
                "or pass --force to write it anyway.")
    Path(output).write_text(json.dumps(document, indent=1))
    stderr.print(f"wrote {output}" + (" [yellow](forced despite violations)[/]"
                                      if not plan.ok else ""))
