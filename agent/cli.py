"""``urbansg agent``: run the vehicle pipeline on a dataset and stream it to a server."""
from __future__ import annotations

import os
from typing import Optional

import typer


def register(app: typer.Typer) -> None:
    @app.command("agent")
    def agent_cmd(
        server: Optional[str] = typer.Option(None, help="server HOST:PORT, or several ingest replicas HOST:PORT,HOST:PORT "
                                                        "to fail over between (omit with --dry-run)"),
        agent_id: str = typer.Option(..., help="this vehicle's agent id (must match its token)"),
        dataset: str = typer.Option(..., help="sim:osm:PATH?seed=N, sim:procedural?..., kitti:PATH or robotcar:PATH"),
        agent_index: int = typer.Option(0, help="which agent of a multi-agent simulation this process drives"),
        token: Optional[str] = typer.Option(None, help="bearer token (default: URBANSG_AGENT_TOKEN)"),
        detector: Optional[str] = typer.Option(None, help="none | sim | labels | onnx (default: sim for sim:, labels for kitti:)"),
        onnx_model: Optional[str] = typer.Option(None, help="ONNX detector file (user-supplied; see docs/AGENT.md)"),
        onnx_prompts: Optional[str] = typer.Option(None, help="JSON of token ids for the prompts"),
        start_at: int = typer.Option(0, help="first frame (start in the middle of the sequence)"),
        max_frames: Optional[int] = typer.Option(None, help="process at most this many frames"),
        time_offset: Optional[float] = typer.Option(None, help="seconds added to source stamps (default: chosen at start)"),
        dry_run: bool = typer.Option(False, help="run the pipeline without a server and print the summary"),
        dump_config: bool = typer.Option(False, help="print the effective agent section of the configuration and exit"),
        progress: bool = typer.Option(True, help="progress bar on stderr"),
        status_file: Optional[str] = typer.Option(None, help="keep this JSON file up to date with the run's progress "
                                                             "(frames, keyframes; for programs)"),
        trajectory_out: Optional[str] = typer.Option(None, help="write the odometry of every frame to this file "
                                                                "(T_odom_lidar, as kiss-icp does)"),
        trajectory_format: str = typer.Option("tum", help="tum | kitti (+ FILE.times.txt) for --trajectory-out"),
    ) -> None:
        """Odometry, keyframes and open-vocabulary perception on each frame, streamed to --server."""
        from urbansg.core.agent_config import dump_config as dump
        from urbansg.core.config import load_settings
        from urbansg.core.errors import ValidationError
        from urbansg.sources.tum import TRAJECTORY_FORMATS

        if trajectory_format not in TRAJECTORY_FORMATS:
            raise ValidationError("--trajectory-format", f"one of {', '.join(TRAJECTORY_FORMATS)}, got "
                                                         f"{trajectory_format!r}")

        config = load_settings().agent
        if dump_config:
            typer.echo(dump(config))
            return
        if dry_run:
            from agent.runner import default_detector_kind, make_detector, run
            from urbansg.sources.spec import open_dataset

            det = make_detector(detector or default_detector_kind(dataset), onnx_model, onnx_prompts)
            summary = run(open_dataset(dataset, agent=agent_index), config, det, None, start_at, max_frames, progress,
                          status_file=status_file)
            _write_trajectory(summary, trajectory_out, trajectory_format)
            typer.echo(_summary_line(agent_id, summary))
            return
        if not server:
            raise typer.BadParameter("--server HOST:PORT is required (or --dry-run)", param_hint="--server")
        from agent.service import stream_agent

        report = stream_agent(server, agent_id, token or os.environ.get("URBANSG_AGENT_TOKEN"), dataset,
                              agent_index, config, detector, start_at, max_frames, time_offset, progress,
                              onnx_model, onnx_prompts, status_file=status_file)
        stats = report.client
        _write_trajectory(report.summary, trajectory_out, trajectory_format)
        typer.echo(_summary_line(agent_id, report.summary) + f"; acked {stats.acked}, rejected {len(stats.rejected)}, "
                   f"reconnects {stats.reconnects}; time offset {report.time_offset_s:.1f} s; T_world_odom "
                   f"{'revision ' + str(report.world.revision) if report.world else 'not received yet'}")
        if stats.rejected or not report.flushed:
            first = stats.rejected[0] if stats.rejected else None
            typer.secho(f"error: {len(stats.rejected)} messages rejected" + (f" (first: {first.code.name} {first.message})"
                        if first else "") + ("" if report.flushed else "; not all messages acknowledged"),
                        fg=typer.colors.RED, err=True)
            raise typer.Exit(1)


def _write_trajectory(summary, path: str | None, fmt: str) -> None:
    if path is None or not summary.trajectory:
        return
    import numpy as np

    from urbansg.sources.tum import write_trajectory

    write_trajectory(path, np.array([t for _, t, _ in summary.trajectory]),
                     np.array([T for *_, T in summary.trajectory]), fmt)


def _summary_line(agent_id: str, s) -> str:
    stages = ", ".join(f"{k} {1e3 * v / max(s.frames, 1):.0f} ms" for k, v in s.stage_s.items())
    return (f"{agent_id}: {s.frames} frames at {s.frames_per_s:.1f}/s ({stages}); {s.keyframes} keyframes, "
            f"{s.odometry_failures} odometry failures ({s.wide_retries} wide retries, {s.degenerate_frames} degenerate "
            f"frames), {s.static_observations} static and "
            f"{s.dynamic_observations} dynamic observations")
