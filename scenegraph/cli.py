"""``urbansg scenegraph``: the scene-graph builder process; heavy imports stay inside the command."""
from __future__ import annotations

from typing import Optional

import typer


def register(app: typer.Typer) -> None:
    @app.command("scenegraph")
    def scenegraph_cmd(db: Optional[str] = typer.Option(None, help="store URL (default: URBANSG_DB)"),
                       once: bool = typer.Option(False, "--once", help="bring the graph up to date once and exit"),
                       poll_s: float = typer.Option(1.0, help="idle wait between steps (seconds)"),
                       wait: bool = typer.Option(False, "--wait",
                                                 help="if another builder runs on the store, wait for it to stop"),
                       ) -> None:
        """Keep the scene graph current under pose revisions and observations (restart-safe).
        One per store: a second one is refused, or waits with --wait."""
        import signal
        import threading

        from urbansg.core.config import load_settings
        from urbansg.core.logs import configure_logging

        settings = load_settings(db=db)
        configure_logging(settings.log.level, settings.log.format)
        url = settings.db
        if once:
            from graph_store import open_store
            from graph_store.worker_lock import worker_lock
            from scenegraph.builder import SceneGraphBuilder

            with open_store(url) as store, worker_lock(store, "scenegraph", wait=wait) as lease:
                report = SceneGraphBuilder(store, settings.scenegraph, lease).step()
            typer.echo(f"revisions {list(report.revisions)}  events {report.events}  "
                       f"placed {report.observations_placed}  keyframes moved {report.keyframes_moved}")
            return
        from scenegraph.builder import run_builder
        from urbansg.lifeline import exit_with_parent

        stop = threading.Event()
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, lambda *_: stop.set())
        exit_with_parent()  # when `urbansg serve` started this process
        run_builder(url, stop, poll_s, settings.scenegraph, wait=wait)
