"""Local tangent plane around the home position: NED metres <-> WGS-84 latitude/longitude/altitude.

Uses PX4's ``map_projection`` (azimuthal equidistant projection on a sphere of the Earth's mean radius), so
positions that MAVSDK converts back with its own flat-earth code agree to centimetres within a few km.
Altitude is AMSL metres; NED z is down, so ``alt = home_alt - z``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

EARTH_RADIUS_M = 6371000.0


@dataclass(frozen=True)
class GeoPoint:
    """A WGS-84 position: degrees and metres above mean sea level."""

    latitude_deg: float
    longitude_deg: float
    altitude_amsl_m: float

    def __post_init__(self) -> None:
        for name in ("latitude_deg", "longitude_deg", "altitude_amsl_m"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"home {name} must be finite, got {getattr(self, name)!r}")
        if not -89.0 <= self.latitude_deg <= 89.0:
            raise ValueError(f"home latitude_deg must be in [-89, 89], got {self.latitude_deg}")
        if not -180.0 <= self.longitude_deg <= 180.0:
            raise ValueError(f"home longitude_deg must be in [-180, 180], got {self.longitude_deg}")


# PX4 SITL's default home (Zurich, the PX4 Gazebo world origin).
DEFAULT_HOME = GeoPoint(47.397742, 8.545594, 488.0)


def ned_to_global(home: GeoPoint, north_m: float, east_m: float, down_m: float) -> tuple[float, float, float]:
    """(lat_deg, lon_deg, alt_amsl_m) of a point given in the home-centred NED frame."""
    lat0 = math.radians(home.latitude_deg)
    lon0 = math.radians(home.longitude_deg)
    x_rad = north_m / EARTH_RADIUS_M
    y_rad = east_m / EARTH_RADIUS_M
    c = math.sqrt(x_rad * x_rad + y_rad * y_rad)
    if c > 1e-12:
        sin_c, cos_c = math.sin(c), math.cos(c)
        lat = math.asin(cos_c * math.sin(lat0) + (x_rad * sin_c * math.cos(lat0)) / c)
        lon = lon0 + math.atan2(y_rad * sin_c, c * math.cos(lat0) * cos_c - x_rad * math.sin(lat0) * sin_c)
    else:
        lat, lon = lat0, lon0
    return math.degrees(lat), math.degrees(lon), home.altitude_amsl_m - down_m


def global_to_ned(home: GeoPoint, latitude_deg: float, longitude_deg: float, altitude_amsl_m: float) -> tuple[float, float, float]:
    """Inverse of :func:`ned_to_global`: (north_m, east_m, down_m) of a WGS-84 point."""
    lat0 = math.radians(home.latitude_deg)
    lon0 = math.radians(home.longitude_deg)
    lat = math.radians(latitude_deg)
    lon = math.radians(longitude_deg)
    cos_d_lon = math.cos(lon - lon0)
    arg = math.sin(lat0) * math.sin(lat) + math.cos(lat0) * math.cos(lat) * cos_d_lon
    arg = max(-1.0, min(1.0, arg))
    c = math.acos(arg)
    k = c / math.sin(c) if abs(c) > 1e-12 else 1.0
    north = k * (math.cos(lat0) * math.sin(lat) - math.sin(lat0) * math.cos(lat) * cos_d_lon) * EARTH_RADIUS_M
    east = k * math.cos(lat) * math.sin(lon - lon0) * EARTH_RADIUS_M
    return north, east, home.altitude_amsl_m - altitude_amsl_m
