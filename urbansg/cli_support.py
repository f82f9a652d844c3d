"""What every command shares: output formats, and which failures a command expects with the one line that tells
the user what to do about each.

Library modules are only looked at when already loaded (an exception of a library that was never imported cannot
have been raised), so the command line starts without importing gRPC, SQLAlchemy or pydantic.
"""
from __future__ import annotations

import sys
from enum import Enum

import typer

from urbansg.core.errors import UrbansgError


class ResultFormat(str, Enum):
    table = "table"
    csv = "csv"
    json = "json"
    parquet = "parquet"


def output_checked(fmt: ResultFormat, out: str | None) -> None:
    """Parquet is binary: it goes to a file, never to a terminal."""
    if fmt is ResultFormat.parquet and not out:
        raise typer.BadParameter("--format parquet writes a file: give --out FILE", param_hint="--out")

_FILE_ERRNOS = {2, 13, 17, 20, 21, 28, 30}  # ENOENT EACCES EEXIST ENOTDIR EISDIR ENOSPC EROFS


def _first_line(exc: BaseException) -> str:
    text = str(getattr(exc, "orig", None) or exc).strip()
    return (text.splitlines() or [type(exc).__name__])[0]


def _grpc_message(exc) -> str | None:
    grpc = sys.modules.get("grpc")
    if grpc is None or not isinstance(exc, grpc.RpcError) or not hasattr(exc, "code"):
        return None
    code = exc.code()
    hint = {"UNAVAILABLE": "is the server running at that address (--server)?",
            "UNAUTHENTICATED": "give a valid token (--token or URBANSG_TOKEN)",
            "PERMISSION_DENIED": "this token may not do that (see docs/SECURITY.md)",
            "DEADLINE_EXCEEDED": "the server did not answer in time; retry, or narrow the request"}.get(code.name)
    return f"{code.name}: {exc.details()}" + (f" - {hint}" if hint else "")


def _database_message(exc) -> str | None:
    sa, psycopg = sys.modules.get("sqlalchemy"), sys.modules.get("psycopg")
    unreachable = ((sa.exc.OperationalError, sa.exc.InterfaceError) if sa else ()) + \
        ((psycopg.OperationalError,) if psycopg else ())
    if unreachable and isinstance(exc, unreachable):
        return (f"cannot reach the database ({_first_line(exc)}): check --db / URBANSG_DB and that the database "
                f"server runs")
    return None


def expected_error_message(exc: BaseException, given: list[str] = ()) -> str | None:
    """The one-line message for an expected failure, or None for a bug (which keeps its traceback). A library's
    error about a field the user gave as an option (``as_of`` from ``--as-of``) names the option."""
    if isinstance(exc, UrbansgError):
        option = "--" + exc.field.replace("_", "-")
        if exc.field and str(exc).startswith(f"{exc.field}:") and any(a.split("=")[0] == option for a in given):
            return option + str(exc)[len(exc.field):]
        return str(exc)
    for describe in (_grpc_message, _database_message):
        message = describe(exc)
        if message is not None:
            return message
    if isinstance(exc, OSError) and exc.errno in _FILE_ERRNOS:
        where = f": {exc.filename}" if exc.filename else ""
        return f"{exc.strerror or _first_line(exc)}{where}"
    return None


def world_checked(value: str) -> str:
    """``--world``: 'procedural' or 'osm:FILE' with a file that exists, checked before anything starts."""
    from pathlib import Path

    if value == "procedural":
        return value
    if not value.startswith("osm:"):
        raise typer.BadParameter(f"{value!r}: use 'procedural' or 'osm:FILE' (an OpenStreetMap extract)")
    if not Path(value[4:]).is_file():
        raise typer.BadParameter(f"no OpenStreetMap file at {value[4:]!r}")
    return value
