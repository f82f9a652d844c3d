"""The store's geodetic origin (table ``geodetic_origin``, migration 0010) and the geodetic reads of the views.

Recorded once: the same origin again is a no-op, a different one is refused, since every stored position (and
every earlier as-of answer) would move with it.
"""
from __future__ import annotations

import time
from typing import NamedTuple

import sqlalchemy as sa

from urbansg.core.errors import NoGeodeticOriginError, OriginConflictError, ValidationError
from urbansg.core.geodetic import ORIGIN_SYNTAX, GeodeticOrigin

WORLD_SRID = 910001  # PostGIS: the world frame as a spatial_ref_sys entry (PostgreSQL's user range); migration 0010
HOW_TO_GIVE_ONE = (f"record where its world frame is with `urbansg db upgrade --db URL --origin {ORIGIN_SYNTAX}` "
                   "(docs/EXPORTS.md, Geodetic coordinates)")


def read_origin(conn: sa.Connection) -> GeodeticOrigin | None:
    row = conn.execute(sa.text("SELECT lat, lon, yaw_deg, altitude_m FROM geodetic_origin")).first()
    return None if row is None else GeodeticOrigin(row.lat, row.lon, row.yaw_deg, row.altitude_m)


def geodetic_origin(store) -> GeodeticOrigin | None:
    with store.read() as conn:
        return read_origin(conn)


def require_origin(store) -> GeodeticOrigin:
    origin = geodetic_origin(store)
    if origin is None:
        raise NoGeodeticOriginError(f"the store has no geodetic origin, so it has no lon/lat: {HOW_TO_GIVE_ONE}")
    return origin


def record_origin(store, origin: GeodeticOrigin, source: str) -> bool:
    """Record ``origin`` as the store's; True if written now, False if the store already had this one."""
    with store.write() as conn:
        known = read_origin(conn)
        if known is not None:
            if known.same_as(origin):
                return False
            raise OriginConflictError(f"origin: the store's world frame already has the origin {known} "
                                      f"(LAT,LON,YAW_DEG[,ALT_M]); {origin} would move everything stored in it")
        conn.execute(sa.text("INSERT INTO geodetic_origin (singleton, lat, lon, yaw_deg, altitude_m, proj, source, "
                             "recorded_at) VALUES (1, :lat, :lon, :yaw, :alt, :proj, :source, :at)"),
                     {"lat": origin.lat, "lon": origin.lon, "yaw": origin.yaw_deg, "alt": origin.altitude_m,
                      "proj": origin.proj, "source": source, "at": time.time()})
        if store.dialect == "postgresql":  # what the views transform from (a stale entry has no origin row left)
            conn.execute(sa.text(f"DELETE FROM spatial_ref_sys WHERE srid = {WORLD_SRID}"))
            conn.execute(sa.text(f"INSERT INTO spatial_ref_sys (srid, auth_name, auth_srid, srtext, proj4text) "
                                 f"VALUES ({WORLD_SRID}, 'urbansg', {WORLD_SRID}, NULL, :proj)"), {"proj": origin.proj})
    return True


# -- the layers as GIS features -------------------------------------------------------------------------------------
class LayerRows(NamedTuple):
    columns: tuple[str, ...]  # attribute names, in order
    rows: list[tuple]  # attribute values, then the WKB of the WGS84 geometry last


_POINT = ("x", "y", "z", "lon", "lat", "alt")
_BOX = ("box_cx", "box_cy", "box_cz", "box_sx", "box_sy", "box_sz", "box_qw", "box_qx", "box_qy", "box_qz")
_VERSION = ("version", "valid_from")
LAYER_VIEWS = {  # layer -> (history view, its columns)
    "objects": ("objects_history", ("object_id", "kind", "label", "confirmed", "existence") + _POINT + _BOX + _VERSION),
    "intersections": ("intersections_history", ("intersection_id", "kind", "label") + _POINT + _VERSION),
    "tracks": ("dynamic_tracks_history", ("track_id", "kind", "label", "parked", "agent_id") + _POINT + _BOX
               + _VERSION),
    "roads": ("roads_history", ("road_id", "label", "road_kind", "from_intersection", "to_intersection", "length_m")
              + _POINT + _VERSION),
}


def layer_rows(store, layer: str, revision: int) -> LayerRows:
    """Every row of ``layer`` as of graph ``revision``, with its attributes JSON and its WGS84 geometry (WKB).
    Roads as of a revision are the road versions live then, with the ends they had when the version began
    (roads_history, migration 0007)."""
    if layer not in LAYER_VIEWS:
        raise ValidationError("layer", f"one of {', '.join(LAYER_VIEWS)}, got {layer!r}")
    view, columns = LAYER_VIEWS[layer]
    wkb = "ST_AsBinary(geom_wgs84)" if store.dialect == "postgresql" else "ST_AsWKB(geom_wgs84)"
    attributes = "CAST(attributes AS TEXT)" if store.dialect == "postgresql" else "CAST(attributes AS VARCHAR)"
    sql = (f"SELECT {', '.join(columns)}, {attributes} AS attributes, {wkb} AS wkb FROM {view} "
           f"WHERE valid_from <= :r AND (valid_to IS NULL OR valid_to > :r) ORDER BY {columns[0]}")
    with store.read() as conn:
        rows = [tuple(r) for r in conn.execute(sa.text(sql), {"r": revision}).all()]
    return LayerRows(columns + ("attributes",), rows)
