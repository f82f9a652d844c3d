"""``urbansg sim``: render a short simulated run to disk and a top-down PNG of it."""
from __future__ import annotations

from typing import List, Optional

import typer


def register(app: typer.Typer) -> None:
    @app.command("sim")
    def sim_cmd(
        dataset: str = typer.Option("sim:procedural?seed=1", help="sim:procedural?seed=N or sim:osm:PATH?seed=N"),
        agents: int = typer.Option(3, help="number of agents"),
        frames: int = typer.Option(30, help="frames per agent (10 Hz)"),
        trajectory: Optional[List[str]] = typer.Option(None, help="TUM trajectory for an agent (repeatable)"),
        out: str = typer.Option("sim-out", help="output folder"),
        seed: Optional[int] = typer.Option(None, help="overrides the seed in the spec"),
        cameras: int = typer.Option(4, help="cameras per vehicle (0: LiDAR only)"),
        width: int = typer.Option(640, help="camera width in pixels"),
        height: int = typer.Option(360, help="camera height in pixels"),
    ) -> None:
        """Simulate agents driving the world: scans, masks, detections and ground truth to --out."""
        from rich.console import Console
        from rich.progress import Progress

        from urbansg.sources.spec import build_simulation
        from urbansg.sources.sim.output import write_run

        opts = {"agents": agents, "frames": frames, "cameras": cameras, "width": width, "height": height}
        if seed is not None:
            opts["seed"] = seed
        sim = build_simulation(dataset, trajectories=tuple(trajectory or ()), **opts)
        with Progress(console=Console(stderr=True)) as bars:
            task = bars.add_task("simulating", total=sim.n_agents * sim.config.frames)
            summary = write_run(sim, out, progress=lambda n=1: bars.advance(task, n))
        typer.echo(f"{summary.out}: {summary.agents} agents, {summary.frames} frames, {summary.points} points, "
                   f"{summary.detections} detections; top-down view in {summary.out / 'world.png'}")
