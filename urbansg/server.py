"""Assembling and running the gRPC server: the roles it was given (ingest + transforms services, the query
service, the hosted SLAM worker and scene-graph builder), health, reflection."""
from __future__ import annotations

import logging
import os
import signal
import threading
from concurrent import futures

import grpc
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection

from graph_store import open_store
from graph_store.migrate import upgrade_to_head
from graph_store.store import Store
from ingest.admission import AdmissionInterceptor, thread_pool_size
from ingest.auth import Authenticator, TokenRegistry, is_loopback as _is_loopback, require_safe_binding
from ingest.servicers import IngestCore, IngestServicer, TransformsServicer
from urbansg.workers import WorkerSupervisor, scene_graph_builder, slam_worker
from ingest.writer import IngestWriter
from urbansg.core.config import ROLES, Settings
from graph_store.report_reads import pipeline_backlog
from urbansg.core.errors import ConfigError, UrbansgError
from urbansg.core.logs import configure_logging
from urbansg.core.metrics import ServerMetrics
from urbansg.v1 import ingest_pb2, ingest_pb2_grpc, transforms_pb2, transforms_pb2_grpc

log = logging.getLogger(__name__)
STANDBY_HEALTH = "urbansg.query.standby"  # SERVING: this query server reads a hot standby
SERVICE_NAMES = (
    ingest_pb2.DESCRIPTOR.services_by_name["IngestService"].full_name,
    transforms_pb2.DESCRIPTOR.services_by_name["TransformsService"].full_name,
)


def authenticator_for(settings: Settings) -> Authenticator:
    require_safe_binding(settings.listen, settings.insecure)
    if settings.insecure:
        log.warning("INSECURE development mode: no authentication on %s", settings.listen)
        return Authenticator(None)
    registry = TokenRegistry.from_settings(settings)
    if not len(registry):
        raise UrbansgError("no bearer tokens configured: set URBANSG_TOKENS='agent1=TOKEN,...' or --tokens-file FILE "
                           "(or --insecure for loopback-only development)")
    return Authenticator(registry)


class IngestServer:
    """The running server. ``port`` is the bound port (useful with listen port 0)."""

    def __init__(self, settings: Settings, store: Store):
        limits = settings.ingest
        self.settings = settings
        self.store = store
        self.stopping = threading.Event()
        self.authenticator = authenticator_for(settings)
        self.standby = store.replay_state().standby  # a PostgreSQL hot standby: read-only, queries only
        if self.standby and set(settings.serve.roles) != {"query"}:
            raise ConfigError(f"{store.url} is a hot standby (read-only, replaying its primary): it serves --roles "
                              "query only; run ingest, slam and scenegraph against the primary")
        # before any untrusted call: DuckDB loses file access and gets its memory cap; user SQL gets its login
        store.confine_for_serving(settings.store.duckdb_memory_limit)
        store.user_sql(settings.query.sql_reader_url)
        roles = settings.serve
        self.writer = IngestWriter(store, limits.write_queue_size, limits.write_batch_max, limits.queue_wait_s) \
            if roles.runs("ingest") else None
        self.health = health.HealthServicer()
        self.metrics = ServerMetrics()
        self._metrics_http = None
        self.server = grpc.server(
            futures.ThreadPoolExecutor(max_workers=thread_pool_size(limits), thread_name_prefix="grpc"),
            interceptors=[AdmissionInterceptor(self.authenticator, limits)],
            # admission (ingest.admission) refuses per class; this only bounds calls queued for a thread
            maximum_concurrent_rpcs=4 * thread_pool_size(limits),
            options=[("grpc.max_receive_message_length", limits.max_message_bytes),
                     ("grpc.max_send_message_length", limits.max_message_bytes),
                     ("grpc.so_reuseport", 0), *keepalive_options(limits)])
        self.service_names: tuple[str, ...] = ()
        if roles.runs("ingest"):  # the agents' side: their streams in, their transforms out
            ingest_pb2_grpc.add_IngestServiceServicer_to_server(
                IngestServicer(store, IngestCore(self.writer, limits), self.authenticator, metrics=self.metrics),
                self.server)
            transforms_pb2_grpc.add_TransformsServiceServicer_to_server(
                TransformsServicer(store, self.authenticator, self.stopping), self.server)
            self.service_names += SERVICE_NAMES
        if roles.runs("query"):  # shares this Store: DuckDB allows only one process to open the file for writing
            from api.servicer import add_to_server as add_query_service
            self.service_names += (add_query_service(self.server, store, self.authenticator, self.stopping,
                                                     settings.query.standby_wait_s, self.metrics),)
        health_pb2_grpc.add_HealthServicer_to_server(self.health, self.server)
        reflection.enable_server_reflection((*self.service_names, health.SERVICE_NAME, reflection.SERVICE_NAME),
                                            self.server)
        self.port = _bind(self.server, settings)
        self.supervisor: WorkerSupervisor | None = None  # made by start(): it restarts failed workers
        self.workers = [make(store, self.stopping, settings) for role, make in
                        (("slam", slam_worker), ("scenegraph", scene_graph_builder)) if roles.runs(role)]
        if store.dialect == "duckdb" and len(roles.roles) < len(ROLES):
            log.warning("serving only %s on DuckDB: one process per database file, so the other roles (%s) cannot run "
                        "anywhere else on it; split roles across processes on PostgreSQL", ", ".join(roles.roles),
                        ", ".join(r for r in ROLES if r not in roles.roles))
        if self.port == 0:
            raise UrbansgError(f"cannot listen on {settings.listen} (address in use or invalid)")

    def _register_gauges(self) -> None:
        """Read at scrape time: the write queue, what the workers still have to do, a standby's replay lag."""
        if self.writer is not None:
            self.metrics.gauge("urbansg_ingest_write_queue_depth", "records waiting to be written",
                               lambda: self.writer.depth)

        def backlog():
            try:
                unplaced, unbuilt = pipeline_backlog(self.store)
            except Exception as exc:  # noqa: BLE001 - a scrape while the store is down reports no backlog
                log.warning("metrics: cannot read the backlog (%s)", exc)
                return
            yield "urbansg_slam_unplaced_keyframes", "keyframes stored that no pose revision has placed yet", unplaced
            yield "urbansg_builder_unapplied_pose_revisions", "pose revisions the scene graph is not built on yet", \
                unbuilt
            if self.standby:
                state = self.store.replay_state()
                yield ("urbansg_standby_replay_age_seconds", "age of the newest commit this standby has replayed",
                       state.last_replay_age_s if state.last_replay_age_s is not None else float("nan"))
        self.metrics.gauges(backlog)

    def _serve_metrics(self) -> None:
        from prometheus_client import start_http_server

        host, _, port = self.settings.serve.metrics.rpartition(":")
        try:
            self._metrics_http, _ = start_http_server(int(port), host or "127.0.0.1", registry=self.metrics.registry)
        except (OSError, ValueError) as exc:
            raise ConfigError(f"serve.metrics: cannot serve metrics on {self.settings.serve.metrics!r} ({exc})") \
                from exc
        log.info("metrics on http://%s/metrics", self.settings.serve.metrics)

    def start(self) -> "IngestServer":
        self._register_gauges()
        if self.settings.serve.metrics:
            self._serve_metrics()
        if self.writer is not None:
            self.writer.start()
        self.server.start()
        for name in ("", *self.service_names):
            self.health.set(name, health_pb2.HealthCheckResponse.SERVING)
        if self.settings.serve.runs("query"):  # answers from a standby trail the primary by its replay lag
            self.health.set(STANDBY_HEALTH, health_pb2.HealthCheckResponse.SERVING if self.standby
                            else health_pb2.HealthCheckResponse.NOT_SERVING)

        def report_workers(all_alive: bool) -> None:  # overall health: NOT_SERVING while a hosted worker is down
            status = health_pb2.HealthCheckResponse
            self.health.set("", status.SERVING if all_alive else status.NOT_SERVING)

        def report_roles(workers) -> None:  # per role: running (leading or standing by), and leading
            status = health_pb2.HealthCheckResponse
            for worker in workers:
                self.health.set(f"urbansg.worker.{worker.name}", status.SERVING if worker.alive else status.NOT_SERVING)
                self.health.set(f"urbansg.worker.{worker.name}.leader",
                                status.SERVING if worker.leads else status.NOT_SERVING)

        self.supervisor = WorkerSupervisor(self.workers, self.stopping, report_workers, on_check=report_roles).start()
        log.info("urbansg serving %s on port %d (%s%s)", ",".join(self.settings.serve.roles), self.port, self.store.url,
                 ", a hot standby" if self.standby else "")
        return self

    def stop(self, grace_s: float = 10.0) -> None:
        """Refuse new calls, let in-flight ones finish (up to grace_s), commit the queue, close the store."""
        self.health.enter_graceful_shutdown()
        self.stopping.set()
        if self._metrics_http is not None:
            self._metrics_http.shutdown()
            self._metrics_http.server_close()
        self.server.stop(grace_s).wait()
        if self.supervisor is not None:  # no restarts from here on
            self.supervisor.stop()
        for worker in self.workers:
            worker.stop()
        if self.writer is not None:
            self.writer.stop()
        self.store.close()


def keepalive_options(limits) -> list[tuple[str, int]]:
    """Long-lived vehicle streams over mobile links: ping idle connections, and let the clients ping us."""
    return [("grpc.keepalive_time_ms", int(limits.keepalive_s * 1000)), ("grpc.keepalive_timeout_ms", 20_000),
            ("grpc.keepalive_permit_without_calls", 1),
            ("grpc.http2.min_ping_interval_without_data_ms", int(limits.client_ping_min_s * 1000)),
            ("grpc.http2.max_pings_without_data", 0)]


def _bind(server: grpc.Server, settings: Settings) -> int:
    if bool(settings.tls_cert) != bool(settings.tls_key):
        raise UrbansgError("TLS needs both --tls-cert and --tls-key (URBANSG_TLS_CERT, URBANSG_TLS_KEY)")
    if not settings.tls_cert:
        if not settings.insecure and not _is_loopback(settings.listen):
            log.warning("serving plaintext gRPC on %s: bearer tokens cross the network unencrypted; "
                        "give --tls-cert/--tls-key", settings.listen)
        return server.add_insecure_port(settings.listen)
    try:
        credentials = grpc.ssl_server_credentials([(settings.tls_key.read_bytes(), settings.tls_cert.read_bytes())])
    except OSError as exc:
        raise UrbansgError(f"cannot read the TLS key or certificate: {exc}") from exc
    return server.add_secure_port(settings.listen, credentials)


def run_server(settings: Settings, *, upgrade: bool = False) -> None:
    """Serve until SIGTERM or SIGINT, then drain."""
    configure_logging(settings.log.level, settings.log.format)
    # the workers it starts as processes read their settings from the environment: the same logging for them
    os.environ.update({"URBANSG_LOG__LEVEL": settings.log.level, "URBANSG_LOG__FORMAT": settings.log.format})
    if upgrade:
        upgrade_to_head(settings.db)
    store = open_store(settings.db)
    try:
        server = IngestServer(settings, store).start()
    except BaseException:
        store.close()
        raise
    print(f"urbansg serving {settings.db} on {settings.listen.rsplit(':', 1)[0]}:{server.port}", flush=True)
    done = threading.Event()
    for signum in (signal.SIGTERM, signal.SIGINT):
        signal.signal(signum, lambda *_: done.set())
    done.wait()
    log.info("shutting down: draining in-flight calls")
    server.stop()
