"""The scene-graph builder: keeps the store's versioned graph current under pose revisions and observations.

``step()`` does, in order:
1. each new pose revision R, one transaction: the keyframes R moves by more than the threshold get their
   new pose, and the keyframes of agents whose map R joined to another their new map (``FusionState.apply_poses``:
   re-transform, re-associate, merge, split; observations of different maps never associate), the tracks with
   observations in them are rebuilt (from the dynamic observations the state keeps, not read back from the store),
   their map-layer keyframe nodes move (new keyframes get a node and odometry edges, R's loop closures become 'loop'
   edges), and for the newest R the roads and intersections are recomputed from the trajectories (stable ids: the
   previous RoadGraph); static observations that waited for a pose are placed in a second graph revision of the
   same transaction. Events are caused by 'pose_revision'/R.
2. new observations in batches, one transaction and graph revision each, caused by 'observation'.
Every transaction also writes ``scene_builder_progress``, so a restarted builder (``builder_state.restore``)
continues with the same node identities. Cost follows what moved: only moved keyframes' observations are
re-placed; roads are recomputed from all trajectories (cheap), and their writes are only the changes.
"""
from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from dataclasses import dataclass, field

from graph_store import scene_inputs as inputs
from graph_store.scene_inputs import BuilderProgress
from graph_store.scene_writer import GraphRevisionWriter
from graph_store.notify import Waiter, notify
from graph_store.worker_lock import check_lease, lead
from urbansg.core.errors import StaleLeaseError
from scenegraph.builder_state import (BuilderState, keyframe_infos, keyframe_maps, moved, remember_dynamic, restore,
                                      static_observation, tracks_of)
from scenegraph.builder_sync import LazyRevision, sync_links, sync_map, sync_roads, sync_tracks, write_fusion_diff
from urbansg.core.scenegraph_config import SceneGraphConfig
from scenegraph.roads import build_road_graph

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class BuildReport:
    revisions: tuple[int, ...]  # graph revisions written
    events: dict[str, int]  # by kind, of the roads, static and dynamic layers
    observations_placed: int  # static and dynamic observations newly placed in the world
    keyframes_moved: int  # keyframes given a new applied pose (moved beyond the threshold, or first pose)
    pose_revisions: int  # pose revisions consumed
    timings: dict[str, float] = field(default_factory=dict)  # seconds per phase
    map_events: dict[str, int] = field(default_factory=dict)  # by kind, of the map layer (keyframe nodes)

    @property
    def changed(self) -> bool:
        return bool(self.revisions)


@dataclass
class _Tally:
    revisions: list = field(default_factory=list)
    placed: int = 0
    moved: int = 0
    pose_revisions: int = 0
    timings: Counter = field(default_factory=Counter)


class SceneGraphBuilder:
    def __init__(self, store, config: SceneGraphConfig = SceneGraphConfig(), lease=None):
        self.store = store
        self.config = config
        self.lease = lease  # graph_store.worker_lock.Lease while leading the role: fences every commit
        self._state: BuilderState | None = None

    @property
    def state(self) -> BuilderState:
        if self._state is None:
            t0 = time.perf_counter()
            self._state = restore(self.store, self.config)
            log.info("scene-graph builder: restored in %.2f s at %s", time.perf_counter() - t0, self._state.progress)
        return self._state

    def step(self) -> BuildReport:
        tally = _Tally()
        state = self.state
        try:
            with self.store.read() as conn:
                revisions = inputs.pose_revisions_after(conn, state.progress.pose_revision)
            for rev in revisions:
                self._pose_revision(rev, rev == revisions[-1], tally)
            while self._observations(tally):
                pass
        except BaseException:
            self._state = None  # the failed transaction rolled back: rebuild from the store next time
            raise
        with self.store.read() as conn:
            events = inputs.event_counts(conn, tally.revisions)
            map_events = inputs.event_counts(conn, tally.revisions, map_layer=True)
        return BuildReport(tuple(tally.revisions), events, tally.placed, tally.moved, tally.pose_revisions,
                           dict(tally.timings), map_events)

    # -- pose revisions ------------------------------------------------------------------------
    def _pose_revision(self, rev: int, newest: bool, tally: _Tally) -> None:
        state, params, t0 = self.state, self.config.builder, time.perf_counter()
        with self.store.write() as conn:
            changed = inputs.keyframe_poses_changed(conn, state.progress.pose_revision, rev)
            new_poses = {k: T for k, T in changed.items() if moved(state.applied.get(k), T, params)}
            state.applied.update(new_poses)
            maps = keyframe_maps(state, inputs.agent_maps(conn, rev), new_poses)
            tally.timings["read_poses"] += time.perf_counter() - t0
            first = LazyRevision(conn, GraphRevisionWriter, "pose_revision", str(rev), rev)
            diff = state.fusion.apply_poses(new_poses, maps)
            touched = write_fusion_diff(first, diff, state)
            tally.timings["static"] += time.perf_counter() - t0
            keys = set().union(*(state.dyn_keys_of_kf.get(k, set()) for k in new_poses))
            touched |= self._tracks(first, keys)
            t1 = time.perf_counter()
            self._map(conn, first, new_poses, state.progress.pose_revision, rev)
            tally.timings["map"] += time.perf_counter() - t1
            t1 = time.perf_counter()
            if newest:
                touched |= self._roads(conn, first, rev)
            sync_links(first, touched, state, self.config.tracks)
            tally.timings["roads_links"] += time.perf_counter() - t1
            waiting = [o for k in new_poses for o in state.pending.pop(k, ())]
            # the second revision reads current versions from the store: the first must be written before it
            # opens, or a node both revisions change would get the same new version number twice
            first.flush()
            second = LazyRevision(conn, GraphRevisionWriter, "observation", "waited for pose revision " + str(rev), rev)
            self._place_static(second, waiting)
            tally.placed += len(waiting)
            self._commit(conn, [first, second], BuilderProgress(rev, state.progress.last_obs_id, 0), tally)
        tally.moved += len(new_poses)
        tally.pose_revisions += 1
        tally.timings["pose_revisions"] += time.perf_counter() - t0

    def _map(self, conn, rev: LazyRevision, new_poses: dict, after: int, until: int) -> None:
        """Keyframe nodes at their new poses, odometry edges, and the loop closures of revisions (after, until]."""
        m = self.state.map_layer
        infos = keyframe_infos(inputs.keyframe_rows(conn, [k for k in new_poses if k not in m.node_of]))
        loops = inputs.loop_edges_between(conn, after, until)
        if new_poses or loops:
            sync_map(rev, new_poses, infos, loops, self.state)

    def _roads(self, conn, rev: LazyRevision, pose_revision: int) -> set[int]:
        """Recompute roads/intersections; when they changed, every 'on' link is re-decided."""
        state = self.state
        graph = build_road_graph(inputs.trajectories(conn, pose_revision), self.config.roads, state.roads)
        if not sync_roads(rev, graph, state):
            return set()
        live = {*state.intersection_node.values(), *state.road_node.values()}
        state.links = {n: link for n, link in state.links.items() if link[1] in live}  # ended with their target
        return {*state.node_of_object.values(), *(node for node, _ in state.track_nodes.values())}

    # -- observations --------------------------------------------------------------------------
    def _observations(self, tally: _Tally) -> bool:
        state, t0 = self.state, time.perf_counter()
        with self.store.write() as conn:
            rows = inputs.observations_after(conn, state.progress.last_obs_id, self.config.builder.observation_batch)
            if not rows:
                return False
            last = rows[-1].obs_id
            rev = LazyRevision(conn, GraphRevisionWriter, "observation", f"{rows[0].obs_id}-{last}",
                               state.progress.pose_revision)
            points = (inputs.static_points(conn, [o.obs_id for o in rows if o.kind == "static"],
                                          self.config.fusion.max_points_per_observation)
                      if self.config.fusion.box_from_points else {})
            static = [s for s in (static_observation(o, self.config.builder, points) for o in rows) if s is not None]
            ready = [s for s in static if s.keyframe in state.applied]
            for s in static:
                if s.keyframe not in state.applied:
                    state.pending.setdefault(s.keyframe, []).append(s)
            touched = self._place_static(rev, ready)
            keys = set()
            for o in rows:
                key = remember_dynamic(state, o)
                if key is not None and o.keyframe in state.applied:  # the others join their track when the pose comes
                    keys.add(key)
                    tally.placed += 1
            touched |= self._tracks(rev, keys)
            sync_links(rev, touched, state, self.config.tracks)
            tally.placed += len(ready)
            self._commit(conn, [rev], BuilderProgress(state.progress.pose_revision, last, 0), tally)
        tally.timings["observations"] += time.perf_counter() - t0
        return True

    def _place_static(self, rev: LazyRevision, observations) -> set[int]:
        if not observations:
            return set()
        touched = write_fusion_diff(rev, self.state.fusion.add_observations(observations), self.state)
        sync_links(rev, touched, self.state, self.config.tracks)
        return touched

    def _tracks(self, rev: LazyRevision, keys: set) -> set[int]:
        """Rebuild the tracks of ``keys`` from the observations read so far (kept in memory)."""
        if not keys:
            return set()
        return sync_tracks(rev, keys, tracks_of(self.state, keys), self.state)

    def _commit(self, conn, revisions: list[LazyRevision], progress: BuilderProgress, tally: _Tally) -> None:
        """Flush the revisions that were opened, then the progress marker, in the caller's transaction (refused,
        rolled back, when this builder's lease ended)."""
        check_lease(conn, self.lease)
        written = [r for r in (rev.flush() for rev in revisions) if r is not None]
        if written:
            notify(conn, "graph_revisions")
        graph_revision = written[-1] if written else self.state.progress.graph_revision
        progress = BuilderProgress(progress.pose_revision, progress.last_obs_id, graph_revision)
        inputs.write_progress(conn, progress)
        self.state.progress = progress
        tally.revisions += written


def run_builder(store_url: str, stop_event: threading.Event | None = None, poll_s: float | None = None,
                config: SceneGraphConfig = SceneGraphConfig(), wait: bool = False) -> None:
    """Run the builder until ``stop_event`` is set (the entry point of ``urbansg scenegraph``)."""
    from graph_store import open_store

    stop_event = stop_event or threading.Event()
    with open_store(store_url) as store:
        run_builder_on(store, stop_event, poll_s, config, wait)


def run_builder_on(store, stop_event: threading.Event, poll_s: float | None = None,
                   config: SceneGraphConfig = SceneGraphConfig(), wait: bool = False) -> None:
    """The builder loop on an open Store (``urbansg serve`` hosts it this way on DuckDB), holding the store's
    scene-graph lock (``wait``: for it to be free)."""
    poll = config.builder.poll_s if poll_s is None else poll_s
    lead(store, "scenegraph", lambda lease: _loop(store, stop_event, poll, config, lease), wait=wait, stop=stop_event)


def _loop(store, stop_event: threading.Event, poll: float, config: SceneGraphConfig, lease=None) -> None:
    waiter = Waiter(store, "ingest", "pose_revisions")
    try:
        _steps(SceneGraphBuilder(store, config, lease), stop_event, poll, config.builder.wake_fallback_s, waiter)
    finally:
        waiter.close()


def _steps(builder: SceneGraphBuilder, stop_event: threading.Event, poll: float, fallback_s: float,
           waiter: Waiter) -> None:
    while not stop_event.is_set():
        try:
            report = builder.step()
        except StaleLeaseError:
            raise
        except Exception:  # keep running: the next step restores from the store
            log.exception("scene-graph builder step failed")
            stop_event.wait(1.0)
            continue
        if report.changed:
            log.info("scene graph: revisions %s, events %s, %d observations placed, %d keyframes moved",
                     list(report.revisions), report.events, report.observations_placed, report.keyframes_moved)
        else:
            waiter.wait(poll, fallback_s, stop_event)
