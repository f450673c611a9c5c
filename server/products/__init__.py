"""Product writers: GeoTIFF, PNG maps, vectors, series files."""
