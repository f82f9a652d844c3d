"""The paper's experiment grid on simulated data: 1, 2 and 3 agents in all combinations, with and without
dynamic-object removal; tables in the structure of CURB-OSG's Tables I (mapping), III (static objects) and
IV (intersections), mean +- std over the combinations of each size, plus merge/split correctness.

Each agent's pipeline runs once per setting (``urbansg.evaluation.record``); each combination is a replay of the
recorded messages into a fresh store with the SLAM worker and the builder in-process (``urbansg.evaluation.replay``).
"""
from __future__ import annotations

import itertools
import math
import time
from dataclasses import dataclass, field

import numpy as np

SETTINGS = (False, True)  # dynamic-point removal off / on


def combinations(n_agents: int) -> list[tuple[int, ...]]:
    """{1},{2},{3},{1,2},{1,3},{2,3},{1,2,3} for three agents (0-based here)."""
    return [c for k in range(1, n_agents + 1) for c in itertools.combinations(range(n_agents), k)]


@dataclass(frozen=True)
class CombinationResult:
    remove_dynamic: bool
    agents: tuple[str, ...]
    report: dict  # RunReport.to_dict()
    merges: tuple[int, int]  # (right, total)
    splits: tuple[int, int]
    replay_s: float


@dataclass(frozen=True)
class GridResult:
    spec: str
    frames: int
    results: tuple[CombinationResult, ...]
    record_s: float
    wall_s: float
    recording: dict = field(default_factory=dict)  # per setting and agent: frames, keyframes, static observations


def evaluate_combination(recording, sim, agents: list[str], frames: int, workdir=None) -> CombinationResult:
    from graph_store import report_reads
    from urbansg.evaluation.groundtruth import build_ground_truth
    from urbansg.evaluation.replay import replay
    from urbansg.evaluation.report import compute_report, judge_events, read_inputs
    from graph_store import open_store

    result = replay(recording, agents, workdir=workdir)
    with open_store(result.store_url) as store:
        stamps = {k: t - recording.time_offset_s for k, t in report_reads.keyframe_stamps(store).items()}
        seen = {a: {v for v in recording.agents[a].static_instance.values() if v is not None} for a in agents}
        gt = build_ground_truth(sim, stamps, {a: recording.agents[a].agent_index for a in agents}, seen,
                                {a: frames for a in agents})
        instance_of = {obs_id: recording.agents[agent].static_instance.get((seq, batch, idx))
                       for obs_id, (agent, seq, batch, idx) in report_reads.static_observation_keys(store).items()}
        report = compute_report(read_inputs(store), gt, {"wall_s": result.wall_s, "slam_s": result.slam_s,
                                                         "builder_s": result.builder_s})
        judged = judge_events(store, instance_of)
    _remove_store(result.store_url)
    return CombinationResult(recording.remove_dynamic, tuple(agents), report.to_dict(), judged["merge"],
                             judged["split"], result.wall_s)


def _remove_store(url: str) -> None:
    import shutil
    from pathlib import Path

    if url.startswith("duckdb:///"):
        shutil.rmtree(Path(url[len("duckdb:///"):]).parent, ignore_errors=True)


def run_grid(spec: str, frames: int, n_agents: int = 3, recordings=None, workdir=None, progress=None) -> GridResult:
    """``progress(stage, done, total)``; ``recordings``: reuse a saved recording (evaluation.record.load)."""
    from urbansg.sources.spec import build_simulation
    from urbansg.evaluation.record import record

    t0 = time.perf_counter()
    if recordings is None:
        recordings = record(spec, n_agents, frames, SETTINGS,
                            progress=(lambda a, k: progress("record " + a, k, frames)) if progress else None)
    record_s = time.perf_counter() - t0
    sim = build_simulation(spec, agents=n_agents, frames=frames, cameras=0)
    combos = combinations(n_agents)
    results = []
    total = len(SETTINGS) * len(combos)
    for setting in SETTINGS:
        rec = recordings[setting]
        for combo in combos:
            agents = [f"agent{i}" for i in combo]
            results.append(evaluate_combination(rec, sim, agents, frames, workdir))
            if progress:
                progress("replay", len(results), total)
    summary = {str(s): {a: {"frames": r.frames, "keyframes": r.keyframes, "static_observations": len(r.static_instance),
                            "record_s": round(r.wall_s, 1)} for a, r in recordings[s].agents.items()} for s in SETTINGS}
    return GridResult(spec, frames, tuple(results), record_s, time.perf_counter() - t0, summary)


# -- tables --------------------------------------------------------------------------------------
def _stat(values) -> str:
    v = [x for x in values if x is not None and not (isinstance(x, float) and math.isnan(x))]
    if not v:
        return "-"
    return f"{np.mean(v):.2f} ± {np.std(v):.2f}" if len(v) > 1 else f"{v[0]:.2f}"


def _rows(grid: GridResult, columns) -> list[str]:
    """One row per number of agents; per setting, each column's mean ± std over the combinations."""
    sizes = sorted({len(r.agents) for r in grid.results})
    head = "| agents | " + " | ".join(f"{name} ({'removal' if s else 'no removal'})"
                                       for s in SETTINGS for name, _ in columns) + " |"
    lines = [head, "|" + "---|" * (1 + len(SETTINGS) * len(columns))]
    for n in sizes:
        cells = []
        for s in SETTINGS:
            group = [r for r in grid.results if len(r.agents) == n and r.remove_dynamic == s]
            cells += [_stat([get(r) for r in group]) for _, get in columns]
        lines.append(f"| {n} | " + " | ".join(cells) + " |")
    return lines


def _mean_over_agents(key):
    return lambda r: float(np.nanmean([a[key] if a[key] is not None else np.nan for a in r.report["agents"].values()])) \
        if any(a[key] is not None for a in r.report["agents"].values()) else None


def tables(grid: GridResult) -> str:
    t1 = [("ATE m", lambda r: r.report["ate_m"]), ("rel. transl. %", _mean_over_agents("rel_trans_pct")),
          ("rel. rot. deg/km", _mean_over_agents("rel_rot_deg_per_km"))]
    so = lambda part, key: (lambda r: (r.report["static_objects"] if part == "any" else
                                       r.report["static_objects"]["seen_by_all_agents"])[key])
    t3 = [(f"{p} {k}", so(part, key)) for part, p in (("any", "ANY"), ("all", "ALL"))
          for key, k in (("precision", "P"), ("recall", "R"), ("miou", "mIoU"))]
    it = lambda part, key: (lambda r: (r.report["intersections"] if part == "all" else
                                       r.report["intersections"][part])[key])
    t4 = [(f"{p} {k}", it(part, key)) for part, p in (("all", "all"), ("turned", "turned"), ("strict", "strict"))
          for key, k in (("precision", "P"), ("recall", "R"), ("f1", "F1"))]
    dt = lambda key, part=None: (lambda r: (r.report["dynamic_tracks"].get(part) or {}).get(key) if part
                                 else r.report["dynamic_tracks"].get(key))
    t5 = [("tracks", dt("count")), ("following", dt("following_fraction")), ("false", dt("false")),
          ("tracks/actor", dt("tracks_per_actor")), ("fragmented actors", dt("fragmented_actors")),
          ("tracks/actor/agent", dt("tracks_per_actor", "per_agent")), ("state right", dt("state_accuracy"))]
    other = [("loops intra", lambda r: r.report["loop_closures"]["intra"]),
             ("loops inter", lambda r: r.report["loop_closures"]["inter"]),
             ("loops wrong", lambda r: r.report["loop_closures"]["wrong"]),
             ("maps joined", lambda r: float(r.report["maps_joined"])),
             ("merges", lambda r: r.merges[1]), ("merges right", lambda r: r.merges[0]),
             ("splits", lambda r: r.splits[1]), ("splits right", lambda r: r.splits[0])]
    out = [f"Grid on `{grid.spec}`, {grid.frames} frames per agent; mean ± std over the agent combinations of each size.",
           "", "**Table I (mapping)** - keyframe poses vs ground truth (ATE: all agents jointly, ground-plane Umeyama "
           "per map; relative errors: KITTI protocol over 100-400 m, mean over agents)", "", *_rows(grid, t1),
           "", "**Table III (static objects)** - same class, centre within 2 m, one to one; ANY: reference = objects "
           "observed by at least one agent of the combination, predictions = all objects; ALL: reference = objects "
           "observed by every agent, predictions = objects fused from every agent's observations", "",
           *_rows(grid, t3[:3]), "", *_rows(grid, t3[3:]),
           "", "**Table IV (intersections)** - paper protocol: nearest reference, correct under 50 m; all = junctions "
           "an agent passed (within 15 m), turned = junctions where an agent turned by more than 45 degrees; strict = "
           "one to one, correct under 15 m, against all passed", "",
           *_rows(grid, t4[:3]), "", *_rows(grid, t4[3:6]), "", *_rows(grid, t4[6:]),
           "", "**Dynamic tracks** - a track follows the real actor (moving actor or parked car) with the smallest median "
           "ground-plane distance to its observations at their times, when under 3 m (ground-truth frame), else it is "
           "false; following = fraction of tracks following an actor; tracks/actor = following tracks per actor "
           "followed (per agent: per actor and agent); fragmented = actors followed by more than one track; state right "
           "= parked/moving agrees with the actor's ground-truth motion over the track's span (parked under 8 m)", "",
           *_rows(grid, t5[:4]), "", *_rows(grid, t5[4:]),
           "", "**Loop closures, maps and scene-graph events** (merge right: the merged nodes' observations belong to "
           "one ground-truth object; split right: the parts belong to different ones)", "",
           *_rows(grid, other[:4]), "", *_rows(grid, other[4:])]
    return "\n".join(out) + "\n"


def to_json(grid: GridResult) -> dict:
    return {"spec": grid.spec, "frames": grid.frames, "record_s": round(grid.record_s, 1),
            "wall_s": round(grid.wall_s, 1), "recording": grid.recording,
            "results": [{"remove_dynamic": r.remove_dynamic, "agents": list(r.agents), "merges": list(r.merges),
                         "splits": list(r.splits), "replay_s": round(r.replay_s, 1), "report": r.report}
                        for r in grid.results]}
