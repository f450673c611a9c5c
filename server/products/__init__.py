"""Product writers: GeoTIFF grids, point clouds (PLY, LAS, TXT), meshes (PLY)."""
