"""Geo-referenced orthophotos: GeoTIFF → north-up metric UTM raster read by windows (`GeoMap`), crops,
lat/lon ↔ UTM, and `prepare_map` (any GeoTIFF → UTM Cloud-Optimized GeoTIFF with overviews).

    from bevpf_core.geo import GeoMap
    geomap = GeoMap.open("ortho.tif")              # any CRS; non-UTM maps converted once, cached
    xy_local = geomap.latlon_to_local(42.3758, -71.1474)
    crop = geomap.crop(xy_local, 768)               # north-up, crop.T_local_crop: crop px → local m
    image, valid, level = geomap.overview(1024)     # the whole map, decimated from its overviews
"""

from bevpf_core.geo.geomap import GeoMap, MapCrop
from bevpf_core.geo.geotiff import (
    DEFAULT_REPROJECT_RES_M_PER_PX,
    Resolution,
    save_geotiff,
)
from bevpf_core.geo.prepare import PreparedMap, prepare_map
from bevpf_core.geo.utm import (
    is_utm_epsg,
    latlon_to_utm,
    utm_epsg_for,
    utm_to_latlon,
    utm_zone_name,
)

__all__ = [
    "DEFAULT_REPROJECT_RES_M_PER_PX",
    "GeoMap",
    "MapCrop",
    "PreparedMap",
    "Resolution",
    "is_utm_epsg",
    "latlon_to_utm",
    "prepare_map",
    "save_geotiff",
    "utm_epsg_for",
    "utm_to_latlon",
    "utm_zone_name",
]
