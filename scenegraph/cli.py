"""``urbansg scenegraph``: the scene-graph builder process, and ``urbansg export geojson|geoparquet``; heavy imports
stay inside the commands."""
from __future__ import annotations

from typing import Optional

import typer


def _group(app: typer.Typer, name: str) -> typer.Typer:
    """The command group ``name`` another package registered (``export``: slam.cli), or a new one."""
    for group in app.registered_groups:
        if group.name == name:
            return group.typer_instance
    group = typer.Typer(no_args_is_help=True, help="export results from the store")
    app.add_typer(group, name=name)
    return group


def _export_gis(fmt: str, db: str | None, layer: str, out: str, as_of: int | None) -> None:
    from graph_store import open_store
    from scenegraph.geo_export import LAYERS, write_layer
    from urbansg.core.config import load_settings
    from urbansg.core.errors import ValidationError

    if layer not in LAYERS:
        raise ValidationError("--layer", f"one of {', '.join(LAYERS)}, got {layer!r}")
    settings = load_settings(db=db)
    with open_store(settings.db, read_only=True) as store:
        current = store.current_graph_revision()
        if as_of is not None and not 0 < as_of <= current:
            raise ValidationError("--as-of", f"no graph revision {as_of} (the store has 1..{current})")
        result = write_layer(store, layer, as_of or current, out, fmt)
    typer.echo(f"{result.path}: {result.layer} as of revision {result.revision}, {result.features} features "
               f"(EPSG:4326 lon/lat)")


def register(app: typer.Typer) -> None:
    export_app = _group(app, "export")
    layer_help = "objects | roads | intersections | tracks"

    @export_app.command("geojson")
    def export_geojson_cmd(db: Optional[str] = typer.Option(None, help="store URL (default: URBANSG_DB)"),
                           layer: str = typer.Option(..., help=layer_help),
                           out: str = typer.Option(..., help="output file (.geojson)"),
                           as_of: Optional[int] = typer.Option(None, help="graph revision (default: current)")) -> None:
        """Write one layer as GeoJSON (RFC 7946, WGS84 lon/lat); needs the store's geodetic origin."""
        _export_gis("geojson", db, layer, out, as_of)

    @export_app.command("geoparquet")
    def export_geoparquet_cmd(db: Optional[str] = typer.Option(None, help="store URL (default: URBANSG_DB)"),
                              layer: str = typer.Option(..., help=layer_help),
                              out: str = typer.Option(..., help="output file (.parquet)"),
                              as_of: Optional[int] = typer.Option(None, help="graph revision (default: current)")
                              ) -> None:
        """Write one layer as GeoParquet (EPSG:4326); needs the store's geodetic origin."""
        _export_gis("geoparquet", db, layer, out, as_of)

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
