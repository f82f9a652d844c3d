"""The ``urbansg`` command line: a thin layer over library functions."""
from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Optional

import click
import typer
from typer.core import TyperGroup

from urbansg.cli_support import ResultFormat, expected_error_message, output_checked, world_checked


class _Commands(TyperGroup):
    """Every command runs inside one error handler: an expected failure (bad input or configuration, a database or
    server that cannot be reached, a missing file) is one line on stderr and exit code 2; a traceback only with
    --debug (or URBANSG_DEBUG=1), or for a real bug."""

    def invoke(self, ctx: click.Context):
        given = [*getattr(ctx, "_protected_args", ()), *ctx.args]  # click empties them while invoking
        try:
            return super().invoke(ctx)
        except (click.exceptions.ClickException, click.exceptions.Exit, click.exceptions.Abort):
            raise
        except Exception as exc:
            message = expected_error_message(exc, given=given)
            if message is None or (ctx.obj or {}).get("debug") or os.environ.get("URBANSG_DEBUG") == "1":
                raise
            click.secho(f"error: {message}", err=True, fg="red")
            ctx.exit(2)


app = typer.Typer(cls=_Commands, no_args_is_help=True, add_completion=False, pretty_exceptions_show_locals=False,
                  help="urbansg: collaborative urban scene graphs")
db_app = typer.Typer(no_args_is_help=True, help="database schema management")
app.add_typer(db_app, name="db")


def _version(value: bool) -> None:
    if value:
        from importlib.metadata import PackageNotFoundError, version

        try:
            typer.echo(f"urbansg {version('urbansg')}")
        except PackageNotFoundError:
            typer.echo("urbansg (not installed: run `pip install -e .` or `make setup`)")
        raise typer.Exit()


@app.callback()
def _main(ctx: typer.Context,
          config: Optional[Path] = typer.Option(None, "--config", exists=True, dir_okay=False, resolve_path=True,
                                                help="TOML configuration file (sections as in `urbansg config`; "
                                                     "default: URBANSG_CONFIG)"),
          debug: bool = typer.Option(False, "--debug", help="show the traceback of a failure"),
          version: bool = typer.Option(False, "--version", callback=_version, is_eager=True,
                                       help="print the version and exit")) -> None:
    ctx.obj = {"debug": debug}
    if config is not None:  # the environment carries it to every process this command starts (hosted workers)
        os.environ["URBANSG_CONFIG"] = str(config)


@app.command("config")
def config_cmd(defaults: bool = typer.Option(False, "--defaults", help="the defaults alone (no file, no URBANSG_*)")
               ) -> None:
    """Print the whole effective configuration (defaults < --config file < URBANSG_* variables) as JSON."""
    from urbansg.core.config import default_settings, dump_settings, load_settings

    typer.echo(dump_settings(default_settings() if defaults else load_settings()))


ORIGIN_HELP = ("LAT,LON[,YAW_DEG[,ALT_M]]: where the store's world frame (the SLAM map frame) is on the Earth: "
               "WGS84 degrees of its origin, its x axis counter-clockwise from east (default 0: x east), the "
               "ellipsoidal height of z = 0; recorded once (docs/EXPORTS.md)")


def _record_origin(url: str, text: str, source: str) -> str:
    """Record ``--origin`` in the store at ``url`` (the same one again is a no-op; another is refused)."""
    from graph_store import open_store
    from graph_store.geodetic import record_origin
    from urbansg.core.geodetic import parse_origin

    origin = parse_origin(text)
    with open_store(url) as store:
        written = record_origin(store, origin, source)
    return f"geodetic origin {origin} " + ("recorded" if written else "already recorded")


@db_app.command("upgrade")
def db_upgrade(db: Optional[str] = typer.Option(None, help="store URL (default: URBANSG_DB)"),
               origin: Optional[str] = typer.Option(None, help=ORIGIN_HELP)) -> None:
    """Create or upgrade the schema to the migration head (and record the world's geodetic origin)."""
    from graph_store.migrate import upgrade_to_head
    from urbansg.core.config import load_settings

    url = load_settings(db=db).db
    if origin is not None:
        from urbansg.core.geodetic import parse_origin

        parse_origin(origin)  # bad text is refused before the schema changes
    rev = upgrade_to_head(url)
    typer.echo(f"{url}: at revision {rev}")
    if origin is not None:
        typer.echo(_record_origin(url, origin, "db upgrade"))


@db_app.command("current")
def db_current(db: Optional[str] = typer.Option(None, help="store URL (default: URBANSG_DB)")) -> None:
    """Show the schema revision of a database and the head this code expects."""
    from graph_store.migrate import current_revision, head_revision
    from urbansg.core.config import load_settings

    url = load_settings(db=db).db
    typer.echo(f"current: {current_revision(url)}  head: {head_revision()}")


@db_app.command("compact")
def db_compact(db: Optional[str] = typer.Option(None, help="store URL (default: URBANSG_DB)"),
               rebuild: bool = typer.Option(False, help="rebuild graph_current_nodes from the current versions first")
               ) -> None:
    """Re-cluster the current scene graph (graph_current_nodes) in Hilbert order: DuckDB's spatial queries skip
    storage by it; the server does this by itself when idle. PostgreSQL needs none (GiST index)."""
    from graph_store import open_store
    from urbansg.core.config import load_settings

    url = load_settings(db=db).db
    with open_store(url) as store:
        rebuilt = store.rebuild_current_nodes() if rebuild else None
        tail, total = store.current_nodes_tail()
        rows = store.compact_current_nodes(force=True)
    if rebuilt is not None:
        typer.echo(f"rebuilt graph_current_nodes from the current versions: {rebuilt} rows")
    if store.dialect == "duckdb":
        typer.echo(f"compacted graph_current_nodes: {rows} rows in Hilbert order ({tail} were unclustered)")
    else:
        typer.echo(f"graph_current_nodes: {total} rows; PostgreSQL answers from its GiST index, nothing to compact")


@app.command("serve")
def serve_cmd(
    db: Optional[str] = typer.Option(None, help="store URL (default: URBANSG_DB)"),
    listen: Optional[str] = typer.Option(None, help="HOST:PORT to bind (default: URBANSG_LISTEN)"),
    tokens_file: Optional[str] = typer.Option(None, help="bearer-token file (JSON)"),
    insecure: bool = typer.Option(False, help="development only: no authentication (loopback only)"),
    upgrade: bool = typer.Option(False, help="upgrade the schema to head before serving"),
    roles: Optional[str] = typer.Option(None, help="what this process runs, comma-separated: ingest, query, slam, "
                                                   "scenegraph (default: serve.roles, all four)"),
    slam: Optional[bool] = typer.Option(None, "--slam/--no-slam", help="add or remove the slam role"),
    scenegraph: Optional[bool] = typer.Option(None, "--scenegraph/--no-scenegraph",
                                              help="add or remove the scenegraph role"),
    tls_cert: Optional[str] = typer.Option(None, help="PEM certificate chain (serve TLS)"),
    tls_key: Optional[str] = typer.Option(None, help="PEM private key"),
    metrics: Optional[str] = typer.Option(None, help="HOST:PORT of a Prometheus /metrics endpoint (serve.metrics)"),
    log_level: Optional[str] = typer.Option(None, help="debug | info | warning | error (log.level)"),
    log_format: Optional[str] = typer.Option(None, help="text | json: one JSON object per line (log.format)"),
    origin: Optional[str] = typer.Option(None, help=ORIGIN_HELP),
) -> None:
    """Run the gRPC ingest server until SIGTERM/SIGINT (in-flight calls are drained)."""
    from urbansg.server import run_server
    from urbansg.core.config import load_settings

    settings = load_settings(db=db, listen=listen, tokens_file=tokens_file, insecure=insecure or None,
                             tls_cert=tls_cert, tls_key=tls_key, serve={"roles": roles, "metrics": metrics},
                             log={"level": log_level, "format": log_format})
    chosen = [r for r in settings.serve.roles if {"slam": slam, "scenegraph": scenegraph}.get(r) is not False]
    chosen += [r for r, on in (("slam", slam), ("scenegraph", scenegraph)) if on and r not in chosen]
    if not chosen:
        from urbansg.core.errors import ConfigError
        raise ConfigError("no role left to run (--roles and --no-slam/--no-scenegraph removed them all)")
    if origin is not None:  # before serving: the store's views give lon/lat from the first request on
        from urbansg.core.geodetic import parse_origin

        parse_origin(origin)
        if upgrade:
            from graph_store.migrate import upgrade_to_head

            upgrade_to_head(settings.db)
        typer.echo(_record_origin(settings.db, origin, "serve"), err=True)
    run_server(settings.model_copy(update={"serve": settings.serve.model_copy(update={"roles": tuple(chosen)})}),
               upgrade=upgrade)


@app.command("query")
def query_cmd(
    sql: str = typer.Argument(..., help="a read-only SQL statement"),
    db: Optional[str] = typer.Option(None, help="store URL (default: URBANSG_DB)"),
    fmt: ResultFormat = typer.Option(ResultFormat.table, "--format",
                                     help="table (rounded for reading; times exact) | csv | json (exact) | parquet"),
    out: Optional[str] = typer.Option(None, "--out", help="write to this file instead of standard output"),
    max_rows: Optional[int] = typer.Option(None, min=1, help="row limit (default: URBANSG_QUERY__MAX_ROWS)"),
    server: Optional[str] = typer.Option(None, "--server", help="send it to the Sql call of a server at HOST:PORT "
                                                                "(works while that server holds a DuckDB file)"),
    token: Optional[str] = typer.Option(None, "--token", help="READ bearer token for --server (default: URBANSG_TOKEN)"),
) -> None:
    """Run read-only SQL against the store (read-only transaction, statement timeout), or through a server."""
    from urbansg.core.config import load_settings
    from urbansg.core.results import write_result

    output_checked(fmt, out)
    settings = load_settings(db=db)
    limits = {"max_rows": max_rows or settings.query.max_rows, "timeout_s": settings.query.statement_timeout_s}
    if server:  # the cells come back as the server's exact text (query.proto SqlResponse)
        from api.client import QueryClient

        with QueryClient(server, token if token is not None else os.environ.get("URBANSG_TOKEN", "")) as client:
            result = client.sql(sql, **limits)
    else:
        from graph_store.readonly import run_readonly_query

        result = run_readonly_query(settings.db, sql, **limits)
    write_result(result, fmt.value, out, sys.stdout)


@app.command("demo")
def demo_cmd(
    agents: int = typer.Option(3, help="number of agent processes"),
    world: str = typer.Option("procedural", callback=world_checked, help="procedural | osm:FILE (an OpenStreetMap extract)"),
    trajectory: Optional[list[str]] = typer.Option(None, help="TUM file agent i follows (repeatable); also its ground truth"),
    seed: Optional[int] = typer.Option(None, help="world and route seed (default: the demo's, 14)"),
    frames: Optional[int] = typer.Option(None, help="LiDAR frames per agent (10 Hz; default: the demo's, 600)"),
    out: str = typer.Option("demo-out", help="output folder (urbansg.duckdb, report.json, trajectories, pictures)"),
    db: Optional[str] = typer.Option(None, help="store URL (default: duckdb in the output folder; PostgreSQL works too)"),
    rolling_lidar: Optional[bool] = typer.Option(None, "--rolling-lidar/--instant-lidar",
                                                 help="LiDAR sweeps with motion distortion (default: the demo's)"),
) -> None:
    """The whole system on a simulated run: server, agents over real gRPC, SLAM, scene graph, evaluation."""
    from urbansg.demo import DemoConfig, run_demo

    given = {k: v for k, v in (("seed", seed), ("frames", frames), ("rolling_lidar", rolling_lidar)) if v is not None}
    run_demo(DemoConfig(agents=agents, world=world, trajectories=tuple(trajectory or ()), out=out, db=db, **given))


def _register_optional_commands() -> None:
    """Commands that packages add (simulator, agent, SLAM, scene graph, queries, pictures, evaluation)."""
    import importlib
    import importlib.util

    for module in ("urbansg.sources.sim.cli", "agent.cli", "slam.cli", "scenegraph.cli", "api.cli", "urbansg.viz.cli", "urbansg.evaluation.cli"):
        if importlib.util.find_spec(module.split(".")[0]) and importlib.util.find_spec(module):
            importlib.import_module(module).register(app)


_register_optional_commands()

def main() -> None:
    """Entry point (errors are handled by the command group, see _Commands)."""
    app()


if __name__ == "__main__":
    main()
