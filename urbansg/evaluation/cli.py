"""``urbansg eval``: the paper's experiment grid on simulated data (tables like CURB-OSG's I, III, IV)."""
from __future__ import annotations

from typing import Optional

import typer

from urbansg.cli_support import world_checked


def eval_spec(world: str, seed: int, agents: int, frames: int, speed: float, blocks: int, width: int, height: int) -> str:
    if world == "procedural":
        base = f"sim:procedural?blocks={blocks}&"
    elif world.startswith("osm:"):
        base = f"sim:osm:{world[4:]}?"
    else:
        raise typer.BadParameter(f"{world!r}: expected procedural or osm:FILE", param_hint="--world")
    return base + f"seed={seed}&agents={agents}&frames={frames}&speed={speed:g}&width={width}&height={height}"


def register(app: typer.Typer) -> None:
    @app.command("eval")
    def eval_cmd(
        world: str = typer.Option("procedural", callback=world_checked, help="procedural | osm:FILE (e.g. osm:../shared/data/osm/oxford_2015.osm)"),
        seed: int = typer.Option(14, help="world and route seed"),
        agents: int = typer.Option(3, help="agents (all their combinations are evaluated)"),
        frames: int = typer.Option(200, help="LiDAR frames per agent (10 Hz)"),
        speed: float = typer.Option(8.0, help="vehicle speed along planned routes, m/s"),
        blocks: int = typer.Option(3, help="procedural city: blocks per side"),
        width: int = typer.Option(256, help="camera width, px"),
        height: int = typer.Option(144, help="camera height, px"),
        out: str = typer.Option("eval-out", help="output folder (grid.json, tables.md, recording.pkl)"),
        recording: Optional[str] = typer.Option(None, help="reuse a recording.pkl instead of running the agents (its world, routes and frames; the other options are ignored)"),
    ) -> None:
        """Run each agent once per setting (with/without dynamic-object removal), replay every combination
        in-process (SLAM worker + scene-graph builder), print the tables."""
        import json
        from pathlib import Path

        from rich.console import Console
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

        from urbansg.evaluation import record as rec
        from urbansg.evaluation.grid import run_grid, tables, to_json

        spec = eval_spec(world, seed, agents, frames, speed, blocks, width, height)
        recordings = rec.load(recording) if recording else None
        if recordings is not None:  # the recording's own world, routes and frames (not the flags' defaults)
            from urbansg.sources.spec import parse_spec

            spec = next(iter(recordings.values())).spec
            frames = int(parse_spec(spec).options.get("frames", frames))
            agents = len(next(iter(recordings.values())).agents)
        from urbansg.core.config import load_settings, write_settings

        folder = Path(out)
        folder.mkdir(parents=True, exist_ok=True)
        console = Console(stderr=True)
        with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                      console=console) as bars:
            tasks: dict[str, int] = {}

            def progress(stage: str, done: int, total: int) -> None:
                if stage not in tasks:
                    tasks[stage] = bars.add_task(stage, total=total)
                bars.update(tasks[stage], completed=done)

            if recordings is None:
                from urbansg.evaluation.record import record

                recordings = record(spec, agents, frames, progress=lambda a, k: progress("record " + a, k, frames))
                rec.save(recordings, folder / "recording.pkl")
            grid = run_grid(spec, frames, agents, recordings, workdir=None, progress=progress)
        text = tables(grid)
        (folder / "tables.md").write_text(text)
        (folder / "grid.json").write_text(json.dumps(to_json(grid), indent=1))
        write_settings(load_settings(), folder / "config.json")
        typer.echo(text)
        typer.echo(f"{len(grid.results)} replays in {grid.wall_s:.0f} s; written {folder / 'tables.md'}, {folder / 'grid.json'}")
