"""A self-contained HTML viewer: one file, the scene graph's whole history embedded as JSON, plain canvas JS.

No network access is needed to open it (no CDN, no fonts, no images): ``viewer.html`` is the page,
``viewer.css`` and ``viewer.js`` are inlined into it, the data goes into a ``application/json`` script tag.
"""
from __future__ import annotations

import json
import math
import pathlib
import time
from importlib import resources

from urbansg.core.geometry import yaw_from_quaternion
from urbansg.viz import render
from urbansg.viz.scene_data import SceneHistory, effective_pose_revisions, scene_history


def _r(v: float, digits: int = 3) -> float:
    return round(float(v), digits)


def _clean(value):
    """JSON-safe attributes (NaN/inf become null, numpy scalars plain numbers)."""
    if isinstance(value, dict):
        return {str(k): _clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_clean(v) for v in value]
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if hasattr(value, "item"):
        return _clean(value.item())
    return value


def style() -> dict:
    """The PNG's colours, so both pictures read the same."""
    return {"agents": list(render.AGENT_COLOURS), "classes": {k: list(v) for k, v in render.CLASS_STYLE.items()},
            "other_classes": list(render.OTHER_CLASS_COLOURS), "road": render.ROAD_COLOUR,
            "inter_loop": render.INTER_LOOP_COLOUR, "intra_loop": render.INTRA_LOOP_COLOUR,
            "parked": render.PARKED_COLOUR, "moving": render.MOVING_COLOUR}


def payload(history: SceneHistory, title: str, source: str) -> dict:
    """The embedded data: compact rows (see viewer.js for the column order)."""
    revisions = list(history.revisions)
    nodes = []
    for v in history.versions:
        box = None if v.box is None else [_r(v.box.size[0]), _r(v.box.size[1]), _r(v.box.size[2]),
                                          _r(yaw_from_quaternion(v.box.quat_wxyz), 4)]
        nodes.append([v.node_id, v.version, v.layer, v.kind, v.label, v.valid_from, v.valid_to,
                      _r(v.position[0]), _r(v.position[1]), _r(v.position[2]), box, _clean(v.attributes)])
    agents = list(history.agents)
    index = {a: i for i, a in enumerate(agents)}
    pose_rows = [[index[p.agent_id], p.seq, p.pose_revision, _r(p.x), _r(p.y)] for p in history.poses]
    return {
        "meta": {"title": title, "source": source, "generated_at": time.time(),
                 "latest_pose_revision": history.latest_pose_revision},
        "style": style(),
        "revisions": [[r.revision, r.cause_kind, r.cause_ref, p, r.created_at]
                      for r, p in zip(revisions, effective_pose_revisions(revisions))],
        "nodes": nodes,
        "edges": [[e[0], e[1], e[2], e[3], e[4], e[5], _clean(e[6])] for e in history.edges],
        "events": [[e.event_id, e.revision, e.kind, e.cause_kind, e.cause_ref, [list(n) for n in e.nodes],
                    _clean(e.details)] for e in history.events],
        "poses": {"agents": agents, "rows": pose_rows},
        "loops": [list(lp) for lp in history.loops],
    }


def _asset(name: str) -> str:
    return resources.files("urbansg.viz").joinpath(name).read_text(encoding="utf-8")


def html_page(data: dict) -> str:
    """The page with CSS, JS and data inlined. ``<`` is escaped in the JSON so no text can close the script tag."""
    blob = json.dumps(data, separators=(",", ":"), allow_nan=False).replace("<", "\\u003c")
    title = data["meta"]["title"].replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")
    page = _asset("viewer.html")
    for marker, text in (("/*__CSS__*/", _asset("viewer.css")), ("/*__JS__*/", _asset("viewer.js")),
                         ("/*__TITLE__*/", title), ("/*__DATA__*/", blob)):
        page = page.replace(marker, text, 1)  # the data last: it may contain the other markers' text
    return page


def source_label(db_url: str) -> str:
    """The store named without credentials."""
    from graph_store.engine import describe_url

    return describe_url(db_url)


def write_viewer_store(store, out_html, title: str = "urbansg scene graph") -> pathlib.Path:
    out = pathlib.Path(out_html)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(html_page(payload(scene_history(store), title, source_label(store.url))), encoding="utf-8")
    return out


def write_viewer(db_url: str, out_html, title: str = "urbansg scene graph") -> pathlib.Path:
    """Open the store at ``db_url`` read-only and write the viewer page to ``out_html``."""
    from graph_store import open_store

    with open_store(db_url, read_only=True) as store:
        return write_viewer_store(store, out_html, title)
