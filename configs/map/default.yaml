# The orthophoto. Non-UTM GeoTIFFs are reprojected once, at load, to the UTM zone of their centre.
path: null              # set per run (--map or --set map.path=...)
res_m_per_px: 0.3       # paper: 0.3 m/px orthophotos
cache_dir: null         # null: a ".bevpf-cache" folder beside the GeoTIFF
block_cache_mb: 256     # MiB of decoded map blocks kept in memory
