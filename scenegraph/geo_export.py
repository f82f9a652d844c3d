"""One layer of the scene graph as GIS features in WGS84: GeoJSON (RFC 7946) or GeoParquet, through GeoPandas.

A feature per row of the layer's view as of a revision (objects, intersections, dynamic tracks: points; roads:
their polylines), with the view's columns as properties (local x, y, z beside lon, lat, alt) and the node's other
attributes as one JSON text (``attributes``). The lon/lat come from the store's views (migration 0010), so a file
says what ``SELECT ... FROM objects`` says; a store without a geodetic origin has none to give and is refused.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from graph_store.geodetic import LAYER_VIEWS, layer_rows, require_origin

FORMATS = ("geojson", "geoparquet")
LAYERS = tuple(LAYER_VIEWS)
CRS = "EPSG:4326"  # RFC 7946 GeoJSON is lon/lat WGS84; GeoPandas and QGIS read the files' CRS as this


@dataclass(frozen=True)
class GeoExport:
    path: str
    layer: str
    revision: int
    features: int


def layer_frame(store, layer: str, revision: int):
    """The layer as of ``revision`` as a GeoDataFrame in EPSG:4326."""
    try:
        import geopandas as gpd
        import shapely
    except ImportError:
        raise ImportError("GIS exports need GeoPandas: pip install 'urbansg[export]'") from None
    require_origin(store)
    found = layer_rows(store, layer, revision)
    columns = {name: [row[k] for row in found.rows] for k, name in enumerate(found.columns)}
    geometry = shapely.from_wkb([row[-1] for row in found.rows]) if found.rows else []
    return gpd.GeoDataFrame(columns, geometry=list(geometry), crs=CRS)


def write_layer(store, layer: str, revision: int, path: str, fmt: str) -> GeoExport:
    frame = layer_frame(store, layer, revision)
    if fmt == "geojson":
        Path(path).unlink(missing_ok=True)  # GDAL's GeoJSON driver will not overwrite
        # RFC7946: lon/lat, no 'crs' member; 9 decimals of a degree are 0.1 mm (GDAL's default of 7 is 1 cm)
        frame.to_file(path, driver="GeoJSON", engine="pyogrio", RFC7946="YES", COORDINATE_PRECISION=9)
    else:
        frame.to_parquet(path)  # GeoParquet 1.x: WKB geometry and the 'geo' metadata with the CRS (PROJJSON)
    return GeoExport(path, layer, revision, len(frame))
