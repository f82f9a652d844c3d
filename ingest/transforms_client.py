"""Follows the server's pose-graph revisions (TransformsService.Subscribe) for one agent and keeps
the latest T_world_odom. Until the SLAM worker publishes one, ``latest`` is None (that is normal)."""
from __future__ import annotations

import logging
import threading
from collections.abc import Sequence
from dataclasses import dataclass

import grpc
import numpy as np

from ingest.client import channel_for
from ingest.wire import matrix_of
from urbansg.v1 import transforms_pb2, transforms_pb2_grpc

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class WorldTransform:
    revision: int
    map_id: str
    T_world_odom: np.ndarray  # 4x4 float64


class TransformsFollower:
    """Background subscription; reconnects with backoff; ``close()`` ends it. ``address``: one server, or several
    ingest replicas of one store ("a,b" or a sequence): a broken stream resubscribes on the next one, from the last
    revision seen (``failovers`` counts the switches)."""

    def __init__(self, address: str | Sequence[str], agent_id: str, token: str | None, backoff_s: float = 0.5,
                 max_backoff_s: float = 10.0) -> None:
        self.agent_id = agent_id
        self.addresses = tuple(a.strip() for a in (address.split(",") if isinstance(address, str) else address)
                               if a.strip())
        if not self.addresses:
            raise ValueError("no server address given")
        self._token = token
        self.failovers = 0
        self._connect(0)
        self._latest: WorldTransform | None = None
        self._lock = threading.Lock()
        self._closing = threading.Event()
        self._call = None
        self._backoff = (backoff_s, max_backoff_s)
        self.revisions_seen = 0
        self._thread = threading.Thread(target=self._run, name=f"transforms-{agent_id}", daemon=True)

    def start(self) -> "TransformsFollower":
        self._thread.start()
        return self

    def _connect(self, index: int) -> None:
        self._index = index
        self.address = self.addresses[index]
        self._channel = channel_for(self.address, self._token)
        self._stub = transforms_pb2_grpc.TransformsServiceStub(self._channel)

    def _fail_over(self) -> None:
        old = self._channel
        self._connect((self._index + 1) % len(self.addresses))
        self.failovers += 1
        old.close()

    @property
    def latest(self) -> WorldTransform | None:
        with self._lock:
            return self._latest

    def _run(self) -> None:
        backoff = self._backoff[0]
        while not self._closing.is_set():
            after = self.latest.revision if self.latest else 0
            try:
                # waiting for a server that is down only makes sense when there is no other to try
                self._call = self._stub.Subscribe(transforms_pb2.SubscribeTransformsRequest(
                    after_revision=after, agent_ids=[self.agent_id]), wait_for_ready=len(self.addresses) == 1)
                for revision in self._call:
                    self._on_revision(revision)
                    backoff = self._backoff[0]
            except grpc.RpcError as error:
                if self._closing.is_set():
                    return
                if error.code() in (grpc.StatusCode.UNAUTHENTICATED, grpc.StatusCode.PERMISSION_DENIED):
                    log.error("transforms subscription refused: %s", error.details())
                    return
                if len(self.addresses) > 1:
                    log.info("transforms stream from %s broke (%s); following %s", self.address, error.code(),
                             self.addresses[(self._index + 1) % len(self.addresses)])
                    self._fail_over()
                    if self._index != 0:  # straight on to the next; a pause only after a round of all of them
                        continue
                log.info("transforms stream broke (%s); retrying in %.1f s", error.code(), backoff)
            self._closing.wait(backoff)
            backoff = min(backoff * 2, self._backoff[1])

    def _on_revision(self, revision: transforms_pb2.PoseGraphRevision) -> None:
        self.revisions_seen += 1
        for agent in revision.agents:
            if agent.agent_id == self.agent_id:
                with self._lock:
                    self._latest = WorldTransform(revision.revision, agent.map_id, matrix_of(agent.T_world_odom))

    def close(self) -> None:
        self._closing.set()
        if self._call is not None:
            self._call.cancel()
        self._thread.join(5.0)
        self._channel.close()
