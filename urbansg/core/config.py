"""The one configuration of every component: sections serve, ingest, query, store, agent, slam, scenegraph.

Read, each overriding the one before: the defaults, a TOML file (``urbansg --config FILE ...`` or
``URBANSG_CONFIG=FILE``; its tables are the sections, e.g. ``[slam]``, ``[scenegraph.fusion]``), ``URBANSG_*``
variables (nested sections joined by ``__``: ``URBANSG_SLAM__SC_THRESHOLD=0.3``), then command-line options.
``urbansg config`` prints the effective configuration, ``urbansg config --defaults`` the defaults; every demo, eval
and export writes the configuration it ran with next to its results (``config.json``).
"""
from __future__ import annotations

import json
import os
from pathlib import Path

from typing import Annotated, Literal

from pydantic import BaseModel, Field, field_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict, TomlConfigSettingsSource

from urbansg.core.agent_config import AgentConfig
from urbansg.core.errors import ConfigError
from urbansg.core.scenegraph_config import SceneGraphConfig
from urbansg.core.slam_config import SlamConfig

CONFIG_FILE_VARIABLE = "URBANSG_CONFIG"


class IngestSettings(BaseModel):
    """Limits and behaviour of the gRPC ingest tier (documented in proto/urbansg/v1/ingest.proto)."""

    max_points: int = Field(500_000, description="most points in one keyframe scan")
    max_message_bytes: int = Field(16 * 1024 * 1024, description="largest gRPC message accepted")
    max_observations: int = Field(1_000, description="most observations in one batch")
    max_object_points: int = Field(50_000, description="most points of one static-object observation")
    max_label_chars: int = Field(200, description="longest free-text label")
    max_future_s: float = Field(300.0, description="keyframe stamps further ahead of the server clock are OUT_OF_RANGE")
    max_past_s: float = Field(10 * 365 * 86400.0, description="keyframe stamps older than this are OUT_OF_RANGE")
    rotation_tolerance: float = Field(1e-4, description="max |R^T R - I| and |det R - 1| for a proper rotation")
    server_deadline_s: float = Field(10.0, description="deadline applied to a call that brings none")
    max_ingest_calls: int = Field(64, description="concurrent RegisterAgent/Submit/Stream calls; further ones get RESOURCE_EXHAUSTED at once")
    max_ingest_calls_per_caller: int = Field(16, description="... of which one token (or, insecure, one connection) may hold")
    max_query_calls: int = Field(16, description="concurrent query and GetLatest calls (their own slots: never ingest's)")
    max_query_calls_per_caller: int = Field(8, description="... of which one token may hold")
    max_subscriptions: int = Field(32, description="concurrent Transforms.Subscribe and SubscribeEvents streams")
    max_subscriptions_per_caller: int = Field(4, description="... of which one token may hold")
    max_open_calls: int = Field(16, description="concurrent unauthenticated health checks")
    max_open_streams: int = Field(8, description="concurrent unauthenticated streams (health watches, reflection)")
    open_stream_max_s: float = Field(300.0, description="an unauthenticated stream is closed after this long")
    open_stream_idle_s: float = Field(30.0, description="a reflection stream that sends nothing this long is closed")
    idle_stream_s: float = Field(600.0, description="a request stream (ingest Stream) that sends nothing this long is closed")
    write_queue_size: int = Field(512, description="messages waiting for the writer; beyond it RESOURCE_EXHAUSTED")
    write_batch_max: int = Field(64, description="messages committed together in one transaction")
    queue_wait_s: float = Field(0.5, description="how long a full write queue may block a caller before RESOURCE_EXHAUSTED")
    keepalive_s: float = Field(60.0, gt=0, description="the server pings a connection idle this long (a vehicle that "
                                                       "vanished without closing is dropped when no answer comes)")
    client_ping_min_s: float = Field(10.0, gt=0, description="clients may ping this often (theirs: every "
                                                             "30 s, ingest.client.KEEPALIVE_S); faster is refused")


class QuerySettings(BaseModel):
    statement_timeout_s: float = Field(30.0, description="read-only SQL statement timeout")
    max_rows: int = Field(10_000, description="most rows returned by a read-only SQL query")
    sql_reader_url: str | None = Field(None, description="PostgreSQL login for user SQL (default: the store URL as "
                                                         "user urbansg_sql_reader, no password); see docs/SECURITY.md")
    standby_wait_s: float = Field(2.0, ge=0.0, le=60.0,
                                  description="on a hot standby, how long a query for a revision not replayed yet "
                                              "waits for it before UNAVAILABLE (docs/DEPLOY.md)")


class LogSettings(BaseModel):
    level: Literal["debug", "info", "warning", "error"] = Field("info", description="the least severe level logged")
    format: Literal["text", "json"] = Field("text", description="text lines, or one JSON object per line")


class StoreSettings(BaseModel):
    duckdb_memory_limit: str = Field("4GB", description="DuckDB's memory cap in the server process (DuckDB's own "
                                                        "default is 80 % of RAM); spills to its temp directory beyond")


ROLES = ("ingest", "query", "slam", "scenegraph")
Role = Literal["ingest", "query", "slam", "scenegraph"]


class ServeSettings(BaseModel):
    """What one `urbansg serve` process runs."""

    roles: Annotated[tuple[Role, ...], NoDecode] = Field(
        ROLES, min_length=1, description="any of ingest (agents' streams and transforms), query, slam (the SLAM "
                                         "worker), scenegraph (the builder); comma-separated")
    metrics: str | None = Field(None, description="HOST:PORT of a Prometheus /metrics endpoint (none when unset; "
                                                  "docs/DEPLOY.md lists the metrics)")

    @field_validator("roles", mode="before")
    @classmethod
    def _comma_separated(cls, value):
        if isinstance(value, str):
            value = [part.strip() for part in value.split(",") if part.strip()]
        return tuple(dict.fromkeys(value))  # each once, in the order given

    def runs(self, role: str) -> bool:
        return role in self.roles


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="URBANSG_", env_nested_delimiter="__", extra="forbid")

    db: str = Field("duckdb:///urbansg.duckdb", description="store URL: duckdb:///PATH or postgresql://...")
    listen: str = Field("127.0.0.1:50051", description="HOST:PORT the gRPC server binds")
    tokens: str | None = Field(None, description="bearer tokens as 'agent_id=token,...' ('*reader=token' for read scope)")
    tokens_file: Path | None = Field(None, description="JSON file {token: {agent_id, scopes}} or {agent_id: token}")
    insecure: bool = Field(False, description="development only: no authentication; refused on non-loopback addresses")
    tls_cert: Path | None = Field(None, description="PEM certificate chain: serve TLS instead of plaintext")
    tls_key: Path | None = Field(None, description="PEM private key for tls_cert")
    data: Path | None = Field(None, description="folder of the shared real data (KITTI, OSM) for tests and demos")
    serve: ServeSettings = ServeSettings()
    ingest: IngestSettings = IngestSettings()
    query: QuerySettings = QuerySettings()
    store: StoreSettings = StoreSettings()
    log: LogSettings = LogSettings()
    agent: AgentConfig = AgentConfig()
    slam: SlamConfig = SlamConfig()
    scenegraph: SceneGraphConfig = SceneGraphConfig()

    @classmethod
    def settings_customise_sources(cls, settings_cls, init_settings, env_settings, dotenv_settings,
                                   file_secret_settings):
        path = os.environ.get(CONFIG_FILE_VARIABLE) or None
        return (init_settings, env_settings, TomlConfigSettingsSource(settings_cls, toml_file=path))


def _given(values: dict) -> dict:
    """Overrides without the options nobody gave (None), nested sections included."""
    out = {}
    for key, value in values.items():
        if isinstance(value, dict):
            value = _given(value)
        if value is not None and value != {}:
            out[key] = value
    return out


def load_settings(**overrides) -> Settings:
    """The effective settings (defaults < config file < URBANSG_* < ``overrides``, e.g. command-line options;
    sections as dicts: ``serve={"roles": "ingest,query"}``). A bad value or unreadable file is a ConfigError naming it."""
    import tomllib

    from pydantic import ValidationError

    path = os.environ.get(CONFIG_FILE_VARIABLE)
    if path and not Path(path).is_file():
        raise ConfigError(f"no configuration file at {path} ({CONFIG_FILE_VARIABLE} / --config)")
    try:
        return Settings(**_given(overrides))
    except ValidationError as exc:
        raise ConfigError(_config_problem(exc)) from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"the configuration file {path} is not valid TOML: {exc}") from None


def default_settings() -> Settings:
    """The defaults alone: no file, no environment."""
    return Settings.model_construct()  # every field at its default; no source is read


def _config_problem(exc) -> str:
    error = exc.errors()[0]
    loc = [p for p in error["loc"] if not isinstance(p, int)]
    path = ".".join(str(p) for p in loc)
    variable = "URBANSG_" + "__".join(str(p).upper() for p in loc)
    more = f" (and {len(exc.errors()) - 1} more)" if len(exc.errors()) > 1 else ""
    return f"bad configuration: {path} ({variable}): {error['msg']}, got {error.get('input')!r}{more}"


def dump_settings(settings: Settings) -> str:
    """The configuration as JSON (every value, full precision), secrets masked."""
    data = json.loads(settings.model_dump_json())
    if data.get("tokens"):
        data["tokens"] = "***"
    return json.dumps(data, indent=2, sort_keys=True)


def write_settings(settings: Settings, path: str | Path) -> Path:
    """Save the configuration a run used next to its results."""
    path = Path(path)
    path.write_text(dump_settings(settings) + "\n")
    return path
