"""`urbansg find`, `urbansg history`, `urbansg events`: against a server (--server) or a database (--db)."""
from __future__ import annotations

import os
import sys
import time
from typing import Optional

import typer

from urbansg.cli_support import ResultFormat, output_checked

NODE_COLUMNS = ("node_id", "version", "layer", "kind", "label", "x", "y", "z", "distance", "text_score",
                "valid_from", "valid_to", "attributes")
EVENT_COLUMNS = ("event_id", "revision", "kind", "cause_kind", "cause_ref", "created_at", "nodes", "details")


def _pair(text: str | None, field: str, n: int = 2) -> tuple[float, ...] | None:
    if text is None:
        return None
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != n:
        raise typer.BadParameter(f"expected {n} comma-separated numbers, got {text!r}", param_hint=field)
    return values


class _Backend:
    """One of: a QueryClient on --server, or the library on a Store opened from --db."""

    def __init__(self, server: str | None, token: str | None, db: str | None):
        self.client = self.store = None
        if server:
            from api.client import QueryClient

            self.client = QueryClient(server, token if token is not None else os.environ.get("URBANSG_TOKEN", ""))
        else:
            from graph_store import open_store
            from urbansg.core.config import load_settings

            self.store = open_store(load_settings(db=db).db, read_only=True)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        (self.client or self.store).close()

    def find(self, query):
        if self.client:
            return self.client.find_nodes(query)
        from api.queries import find_nodes

        return find_nodes(self.store, query)

    def history(self, node_id: int):
        if self.client:
            return self.client.node_history(node_id)
        from api.queries import node_history

        return node_history(self.store, node_id)

    def events(self, since: int, until: int | None):
        if self.client:
            return self.client.events(since, until)
        from api.queries import events_between

        return events_between(self.store, since, until)


def _version_row(v, distance=None, score=None) -> tuple:
    return (v.node_id, v.version, v.layer, v.kind, v.label, *v.position, distance, score, v.valid_from, v.valid_to,
            v.attributes)


def _event_row(e) -> tuple:
    return (e.event_id, e.revision, e.kind, e.cause_kind, e.cause_ref, e.created_at,
            " ".join(f"{n}:{r}" for n, r in e.nodes), e.details)


def _table(columns, rows):
    from urbansg.core.results import QueryResult

    return QueryResult(tuple(columns), tuple(rows), False)


def _emit(result, fmt: ResultFormat, out: str | None, **extra) -> None:
    """One result in one format; JSON carries ``extra`` (e.g. the graph revision) in the same document."""
    from urbansg.core.results import json_text, result_document, write_result, write_text

    if fmt is ResultFormat.json:
        write_text(json_text(result_document(result, **extra)), out, sys.stdout)
        return
    write_result(result, fmt.value, out, sys.stdout)
    if fmt is ResultFormat.table and extra:
        typer.echo("(" + ", ".join(f"{k.replace('_', ' ')} {v}" for k, v in extra.items()) + ")")


SERVER = typer.Option(None, "--server", help="query a server at HOST:PORT (else the database --db)")
TOKEN = typer.Option(None, "--token", help="READ bearer token for --server (default: URBANSG_TOKEN)")
DB = typer.Option(None, "--db", help="store URL (default: URBANSG_DB)")
FORMAT = typer.Option(ResultFormat.table, "--format", help="table | csv | json | parquet (csv, json: exact)")
OUT = typer.Option(None, "--out", help="write to this file instead of standard output")


def register(app: typer.Typer) -> None:
    @app.command("find")
    def find_cmd(
        near: Optional[str] = typer.Option(None, help="X,Y: the reference point of --radius / --knn"),
        radius: Optional[float] = typer.Option(None, help="within this many metres of --near"),
        knn: Optional[int] = typer.Option(None, help="the K nearest to --near"),
        box: Optional[str] = typer.Option(None, help="MIN_X,MIN_Y,MAX_X,MAX_Y"),
        near_node: Optional[int] = typer.Option(None, help="on or near this road / intersection node id"),
        node_distance: float = typer.Option(5.0, help="metres from --near-node"),
        layer: Optional[str] = typer.Option(None, help="static, road, dynamic, map, ..."),
        label: Optional[str] = typer.Option(None, help="exact label"),
        text: Optional[str] = typer.Option(None, help="open-vocabulary text, e.g. 'traffic signal'"),
        min_score: float = typer.Option(0.5, help="text similarity threshold (cosine, -1..1)"),
        as_of: Optional[int] = typer.Option(None, "--as-of", help="as of this graph revision"),
        at_time: Optional[float] = typer.Option(None, "--at-time", help="as of this time (Unix seconds)"),
        limit: int = typer.Option(1000, help="most results"),
        server: Optional[str] = SERVER, token: Optional[str] = TOKEN, db: Optional[str] = DB,
        fmt: ResultFormat = FORMAT, out: Optional[str] = OUT,
    ) -> None:
        """Find scene-graph nodes; all given filters combine (AND)."""
        from api.queries import NodeQuery

        output_checked(fmt, out)
        query = NodeQuery(box=_pair(box, "--box", 4), near=_pair(near, "--near"), radius=radius, k=knn,
                          near_node=near_node, node_distance=node_distance if near_node else 0.0, layer=layer,
                          label=label, text=text, min_score=min_score, revision=as_of, at_time=at_time, limit=limit)

        with _Backend(server, token, db) as backend:
            result = backend.find(query)
        rows = [_version_row(m.node, m.distance, m.text_score) for m in result.matches]
        _emit(_table(NODE_COLUMNS, rows), fmt, out, graph_revision=result.revision)

    @app.command("history")
    def history_cmd(node: int = typer.Argument(..., help="node id"), server: Optional[str] = SERVER,
                    token: Optional[str] = TOKEN, db: Optional[str] = DB, fmt: ResultFormat = FORMAT,
                    out: Optional[str] = OUT,
                    events: bool = typer.Option(False, "--events", help="csv / parquet hold one table: write the "
                                                "events instead of the versions (table and json show both)")) -> None:
        """Every version of a node, then the events behind them."""
        from urbansg.core.results import json_text, result_document, write_result, write_text

        output_checked(fmt, out)
        with _Backend(server, token, db) as backend:
            history = backend.history(node)
        versions = _table(NODE_COLUMNS, [_version_row(v) for v in history.versions])
        caused_by = _table(EVENT_COLUMNS, [_event_row(e) for e in history.events])
        if fmt is ResultFormat.json:
            document = {"node_id": node, "versions": result_document(versions), "events": result_document(caused_by)}
            write_text(json_text(document), out, sys.stdout)
        elif fmt is ResultFormat.table:
            write_text(format_tables(versions, caused_by), out, sys.stdout)
        else:
            write_result(caused_by if events else versions, fmt.value, out, sys.stdout)

    @app.command("events")
    def events_cmd(since: int = typer.Option(0, "--since", help="events of revisions after this one"),
                   until: Optional[int] = typer.Option(None, "--until", help="up to this revision (inclusive)"),
                   follow: bool = typer.Option(False, "--follow", help="keep printing new events (Ctrl-C ends)"),
                   server: Optional[str] = SERVER, token: Optional[str] = TOKEN, db: Optional[str] = DB,
                   fmt: ResultFormat = FORMAT, out: Optional[str] = OUT) -> None:
        """Events of the scene graph between two revisions (or, with --follow, as they are written)."""
        output_checked(fmt, out)
        if follow:
            _follow(server, token, db, since)
            return
        with _Backend(server, token, db) as backend:
            _emit(_table(EVENT_COLUMNS, [_event_row(e) for e in backend.events(since, until)]), fmt, out)


def format_tables(*results) -> str:
    from urbansg.core.results import format_result

    return "\n".join(format_result(r, "table") for r in results)


def _follow(server, token, db, since: int) -> None:
    """One CSV line per event as it arrives (a server streams them; a database is polled)."""
    import csv

    from urbansg.core.results import exact_text

    writer = csv.writer(sys.stdout, lineterminator="\n")
    writer.writerow(EVENT_COLUMNS)
    sys.stdout.flush()
    try:
        if server:
            from api.client import QueryClient

            with QueryClient(server, token) as client:
                for event in client.subscribe_events(since):
                    writer.writerow([exact_text(v) for v in _event_row(event)])
                    sys.stdout.flush()
        else:
            from api.queries import events_between
            from graph_store import open_store
            from urbansg.core.config import load_settings

            with open_store(load_settings(db=db).db, read_only=True) as store:
                while True:
                    for event in events_between(store, since):
                        writer.writerow([exact_text(v) for v in _event_row(event)])
                        since = max(since, event.revision)
                    sys.stdout.flush()
                    time.sleep(0.5)
    except KeyboardInterrupt:
        pass
