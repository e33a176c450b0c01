"""Latitude/longitude ↔ UTM with pyproj (WGS 84 UTM zones, EPSG 326xx north / 327xx south)."""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from pyproj import CRS, Transformer


def utm_epsg_for(lat_deg: float, lon_deg: float) -> int:
    """EPSG code of the WGS 84 UTM zone containing (lat, lon): 326zz north, 327zz south.

    Uses the plain 6° zones (no Norway/Svalbard exceptions), which is what orthophoto providers use.
    """
    if not (-80.0 <= lat_deg <= 84.0):
        raise ValueError(f"latitude {lat_deg}° is outside the UTM range [-80°, 84°]")
    zone = int((((lon_deg + 180.0) % 360.0) // 6.0) + 1)
    return (32600 if lat_deg >= 0 else 32700) + zone


def utm_zone_name(epsg: int) -> str:
    """'19N' for EPSG:32619, '50S' for EPSG:32750."""
    if 32601 <= epsg <= 32660:
        return f"{epsg - 32600}N"
    if 32701 <= epsg <= 32760:
        return f"{epsg - 32700}S"
    raise ValueError(f"EPSG:{epsg} is not a WGS 84 UTM zone")


def is_utm_epsg(epsg: int | None) -> bool:
    return epsg is not None and (32601 <= epsg <= 32660 or 32701 <= epsg <= 32760)


@lru_cache(maxsize=64)
def _transformer(src_epsg: int, dst_epsg: int) -> Transformer:
    return Transformer.from_crs(CRS.from_epsg(src_epsg), CRS.from_epsg(dst_epsg), always_xy=True)


def latlon_to_utm(lat_deg, lon_deg, epsg: int | None = None) -> tuple[np.ndarray, np.ndarray, int]:
    """Convert WGS 84 latitude/longitude (degrees) to UTM easting/northing (float64 metres).

    Args:
        lat_deg, lon_deg: scalars or arrays of the same shape.
        epsg: target UTM zone; None picks the zone of the first point.

    Returns:
        (easting, northing, epsg).
    """
    lat = np.asarray(lat_deg, dtype=np.float64)
    lon = np.asarray(lon_deg, dtype=np.float64)
    if epsg is None:
        epsg = utm_epsg_for(float(lat.flat[0]), float(lon.flat[0]))
    easting, northing = _transformer(4326, epsg).transform(lon, lat)
    return np.asarray(easting, dtype=np.float64), np.asarray(northing, dtype=np.float64), epsg


def utm_to_latlon(easting, northing, epsg: int) -> tuple[np.ndarray, np.ndarray]:
    """Convert UTM easting/northing (metres) in zone `epsg` to WGS 84 (lat, lon) in degrees."""
    lon, lat = _transformer(epsg, 4326).transform(
        np.asarray(easting, dtype=np.float64), np.asarray(northing, dtype=np.float64)
    )
    return np.asarray(lat, dtype=np.float64), np.asarray(lon, dtype=np.float64)
