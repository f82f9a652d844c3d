"""The server's metrics for operators, in Prometheus' format (`urbansg serve --metrics HOST:PORT`, docs/DEPLOY.md).

One registry per server (several servers in one test process do not share counters). The servicers count what
they answer; gauges read at scrape time (write-queue depth, what the SLAM worker and the builder still have to do,
a standby's replay lag) are registered by the server that knows where to read them.
"""
from __future__ import annotations

from typing import Callable, Iterable

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram
from prometheus_client.core import GaugeMetricFamily

LATENCY_BUCKETS_S = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0)


class ServerMetrics:
    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        self._messages = Counter("urbansg_ingest_messages", "ingest messages answered, by payload and outcome "
                                 "(stored, duplicate, or the status code of a refusal)", ["kind", "outcome"],
                                 registry=self.registry)
        self._ack = Histogram("urbansg_ingest_ack_seconds", "from a message's arrival at the server to its answer",
                              buckets=LATENCY_BUCKETS_S, registry=self.registry)
        self._queries = Histogram("urbansg_query_seconds", "query calls, by method and status code",
                                  ["method", "code"], buckets=LATENCY_BUCKETS_S, registry=self.registry)

    def answered(self, kind: str, code: str, duplicate: bool, seconds: float) -> None:
        """One ingest message answered: ``code`` is the name of its gRPC status."""
        outcome = "duplicate" if duplicate else "stored" if code == "OK" else code.lower()
        self._messages.labels(kind or "none", outcome).inc()
        self._ack.observe(seconds)

    def queried(self, method: str, code: str, seconds: float) -> None:
        self._queries.labels(method, code).observe(seconds)

    def gauge(self, name: str, documentation: str, read: Callable[[], float]) -> None:
        """A value read when scraped."""
        Gauge(name, documentation, registry=self.registry).set_function(read)

    def gauges(self, read: Callable[[], Iterable[tuple[str, str, float]]]) -> None:
        """Several values read together when scraped: ``read`` yields (name, documentation, value)."""
        self.registry.register(_ReadTogether(read))


class _ReadTogether:
    def __init__(self, read):
        self._read = read

    def collect(self):
        for name, documentation, value in self._read():
            yield GaugeMetricFamily(name, documentation, value=value)

    def describe(self):
        return []  # read at scrape time only (describing would read the store at registration)
