"""Geo-referenced orthophotos: GeoTIFF → north-up metric UTM raster (`GeoMap`), crops, lat/lon ↔ UTM.

    from bevpf_core.geo import GeoMap
    geomap = GeoMap.open("ortho.tif")              # any CRS; non-UTM maps reprojected once, cached
    xy_local = geomap.latlon_to_local(42.3758, -71.1474)
    crop = geomap.crop(xy_local, 768)               # north-up, crop.T_local_crop: crop px → local m
"""

from bevpf_core.geo.geomap import GeoMap, MapCrop
from bevpf_core.geo.geotiff import DEFAULT_REPROJECT_RES_M_PER_PX, Resolution, load_utm_raster, save_geotiff
from bevpf_core.geo.utm import is_utm_epsg, latlon_to_utm, utm_epsg_for, utm_to_latlon, utm_zone_name

__all__ = [
    "DEFAULT_REPROJECT_RES_M_PER_PX",
    "GeoMap",
    "MapCrop",
    "Resolution",
    "is_utm_epsg",
    "latlon_to_utm",
    "load_utm_raster",
    "save_geotiff",
    "utm_epsg_for",
    "utm_to_latlon",
    "utm_zone_name",
]
