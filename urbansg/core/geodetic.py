"""Where a store's world frame is on the Earth: its geodetic origin, and local metres <-> WGS84 lon/lat.

The world frame is the SLAM map frame (the first agent's first keyframe, or ``slam.anchor_pose``): x, y, z metres,
z up. It is tied to the Earth only when someone says where its origin is and which way its x axis points, so an
origin is a statement about that frame, never a guess:

- ``lat``, ``lon``: WGS84 degrees of the world frame's (0, 0);
- ``yaw_deg``: the direction of the world x axis, counter-clockwise from east (0: x east, y north; 90: x north);
- ``altitude_m``: the ellipsoidal height of z = 0, when known (else no altitude is given out).

Local east/north metres are an azimuthal equidistant projection on the WGS84 ellipsoid centred on the origin
(PROJ ``aeqd``): the distance and the direction from the origin to every point are the true geodesic ones. The
same PROJ definition (``GeodeticOrigin.proj``) is what the database views transform with (migration 0010) and what
:class:`LocalFrame` uses through pyproj, so SQL and Python agree to the PROJ versions' round-off.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from urbansg.core.errors import ValidationError

ORIGIN_SYNTAX = "LAT,LON[,YAW_DEG[,ALT_M]]"


@dataclass(frozen=True)
class GeodeticOrigin:
    lat: float
    lon: float
    yaw_deg: float = 0.0
    altitude_m: float | None = None

    def __post_init__(self) -> None:
        for name in ("lat", "lon", "yaw_deg", "altitude_m"):
            value = getattr(self, name)
            if value is not None and not math.isfinite(value):
                raise ValidationError("origin", f"{name} must be a finite number, got {value!r}")
        if not -90.0 < self.lat < 90.0:  # the projection's north is undefined at a pole
            raise ValidationError("origin", f"lat must be in (-90, 90) degrees, got {self.lat!r}")
        if not -180.0 <= self.lon <= 180.0:
            raise ValidationError("origin", f"lon must be in [-180, 180] degrees, got {self.lon!r}")

    @property
    def proj(self) -> str:
        """The world frame's east/north plane as a PROJ CRS (before the yaw rotation)."""
        return (f"+proj=aeqd +lat_0={self.lat!r} +lon_0={self.lon!r} +x_0=0 +y_0=0 +ellps=WGS84 +units=m "
                f"+no_defs +type=crs")

    def same_as(self, other: "GeodeticOrigin") -> bool:
        """Equal up to float noise of a re-typed value (1e-9 degrees is 0.1 mm; altitude to the micrometre)."""
        close = all(math.isclose(a, b, rel_tol=0.0, abs_tol=1e-9) for a, b in
                    ((self.lat, other.lat), (self.lon, other.lon), (self.yaw_deg, other.yaw_deg)))
        if (self.altitude_m is None) != (other.altitude_m is None):
            return False
        return close and (self.altitude_m is None or abs(self.altitude_m - other.altitude_m) < 1e-6)

    def __str__(self) -> str:
        alt = "" if self.altitude_m is None else f",{self.altitude_m!r}"
        return f"{self.lat!r},{self.lon!r},{self.yaw_deg!r}{alt}"


def parse_origin(text: str) -> GeodeticOrigin:
    """``LAT,LON[,YAW_DEG[,ALT_M]]`` (what ``--origin`` takes) -> origin; bad text names the field ``origin``."""
    parts = [p.strip() for p in text.split(",")]
    if not 2 <= len(parts) <= 4:
        raise ValidationError("origin", f"expected {ORIGIN_SYNTAX}, got {text!r}")
    try:
        values = [float(p) for p in parts]
    except ValueError:
        raise ValidationError("origin", f"expected numbers as {ORIGIN_SYNTAX}, got {text!r}") from None
    return GeodeticOrigin(*values)


class LocalFrame:
    """World-frame metres <-> WGS84 lon/lat about one origin (pyproj; the [export] extra)."""

    def __init__(self, origin: GeodeticOrigin):
        try:
            from pyproj import Transformer
        except ImportError:  # pragma: no cover - depends on the installation
            raise ImportError("geodetic coordinates need pyproj: pip install 'urbansg[export]'") from None
        self.origin = origin
        self._to_geo = Transformer.from_crs(origin.proj, "OGC:CRS84", always_xy=True)
        self._yaw = math.radians(origin.yaw_deg)

    def to_lonlat(self, x, y):
        """World x, y (metres) -> (lon, lat) degrees (arrays or floats)."""
        c, s = math.cos(self._yaw), math.sin(self._yaw)
        return self._to_geo.transform(c * x - s * y, s * x + c * y)

    def from_lonlat(self, lon, lat):
        """(lon, lat) degrees -> world x, y (metres)."""
        from pyproj.enums import TransformDirection

        east, north = self._to_geo.transform(lon, lat, direction=TransformDirection.INVERSE)
        c, s = math.cos(self._yaw), math.sin(self._yaw)
        return c * east + s * north, -s * east + c * north
