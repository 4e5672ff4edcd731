"""Local NED <-> WGS-84 around a home point (flat-earth, as autopilots do near home).

Good to centimetres within a few kilometres of home, which is the SITL's world.
"""

from __future__ import annotations

import math

__all__ = ["EARTH_RADIUS_M", "global_to_ned", "ned_to_global"]

EARTH_RADIUS_M = 6_378_137.0


def ned_to_global(
    north_m: float,
    east_m: float,
    down_m: float,
    home_lat_deg: float,
    home_lon_deg: float,
    home_alt_m: float,
) -> tuple[float, float, float]:
    """(lat deg, lon deg, alt m AMSL) of a local NED point."""
    lat = home_lat_deg + math.degrees(north_m / EARTH_RADIUS_M)
    lon = home_lon_deg + math.degrees(
        east_m / (EARTH_RADIUS_M * math.cos(math.radians(home_lat_deg)))
    )
    return lat, lon, home_alt_m - down_m


def global_to_ned(
    lat_deg: float,
    lon_deg: float,
    alt_m: float,
    home_lat_deg: float,
    home_lon_deg: float,
    home_alt_m: float,
) -> tuple[float, float, float]:
    """Local NED of a WGS-84 point (the inverse of :func:`ned_to_global`)."""
    n = math.radians(lat_deg - home_lat_deg) * EARTH_RADIUS_M
    e = math.radians(lon_deg - home_lon_deg) * EARTH_RADIUS_M * math.cos(math.radians(home_lat_deg))
    return n, e, home_alt_m - alt_m
