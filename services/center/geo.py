"""Site frame ↔ latitude/longitude around a geographic origin (DESIGN §9: site is ENU).

A building is at most a few hundred metres across, so a local tangent plane with the
WGS84 radii of curvature at the origin is exact to millimetres there; no projection
library is needed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

_A = 6378137.0  # WGS84 semi-major axis (m)
_E2 = 6.69437999014e-3  # WGS84 first eccentricity squared


@dataclass(frozen=True)
class GeoOrigin:
    """Latitude/longitude (degrees) of the site frame's origin; x points east, y north."""

    lat: float
    lon: float

    def __post_init__(self) -> None:
        if not (-90 < self.lat < 90 and -180 <= self.lon <= 180):
            raise ValueError(f"geo origin {self.lat},{self.lon} is not a latitude,longitude")

    @classmethod
    def parse(cls, text: str) -> GeoOrigin:
        """``"lat,lon"`` in degrees."""
        parts = text.split(",")
        try:
            lat, lon = (float(p) for p in parts)
        except ValueError:
            raise ValueError(f"geo origin {text!r}: expected 'lat,lon' in degrees") from None
        return cls(lat, lon)

    def _radii(self) -> tuple[float, float]:
        """Meridian (north) and prime-vertical (east) radii of curvature at the origin."""
        s = math.sin(math.radians(self.lat))
        w = 1.0 - _E2 * s * s
        return _A * (1 - _E2) / w**1.5, _A / math.sqrt(w)

    def to_site(self, lat: float, lon: float) -> tuple[float, float]:
        """(x east, y north) in metres of a latitude/longitude."""
        m, n = self._radii()
        dlon = (lon - self.lon + 180.0) % 360.0 - 180.0
        return (math.radians(dlon) * n * math.cos(math.radians(self.lat)),
                math.radians(lat - self.lat) * m)

    def linear(self) -> tuple[float, float, float, float]:
        """(lat0, degrees of latitude per metre north, lon0, degrees of longitude per metre
        east): ``lat = lat0 + dlat·y``, ``lon = lon0 + dlon·x`` (then wrapped to ±180)."""
        m, n = self._radii()
        return (self.lat, math.degrees(1.0 / m), self.lon,
                math.degrees(1.0 / (n * math.cos(math.radians(self.lat)))))

    def to_geo(self, x: float, y: float) -> tuple[float, float]:
        """(lat, lon) in degrees of a site position."""
        lat0, dlat, lon0, dlon = self.linear()
        return lat0 + dlat * y, (lon0 + dlon * x + 180.0) % 360.0 - 180.0

    @classmethod
    def from_fix(cls, x: float, y: float, lat: float, lon: float) -> GeoOrigin:
        """The origin implied by a report that has both a site position and a fix."""
        guess = cls(lat, lon)
        m, n = guess._radii()
        lat0 = lat - math.degrees(y / m)
        lon0 = lon - math.degrees(x / (n * math.cos(math.radians(lat0))))
        return cls(lat0, (lon0 + 180.0) % 360.0 - 180.0)
