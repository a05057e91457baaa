"""Vector maps: one typed model, readers for nuScenes / GeoJSON / Argoverse 2 / Lanelet2 / OpenStreetMap,
and rasterization into base maps.

>>> from bevclassic.vector import read_vector_map, rasterize, map_frame_for  # doctest: +SKIP
>>> vmap = read_vector_map("mapping_example.osm", "lanelet2")               # doctest: +SKIP
>>> base = rasterize(vmap, map_frame_for(vmap.bounds, 0.5))                  # doctest: +SKIP
"""
from .io import READERS, guess_format, read_vector_map
from .model import AreaFeature, LineFeature, VectorMap, make_area, make_line
from .rasterize import map_frame_for, rasterize, render_vector_query

__all__ = ["READERS", "read_vector_map", "guess_format", "AreaFeature", "LineFeature", "VectorMap",
           "make_area", "make_line", "rasterize", "map_frame_for", "render_vector_query"]
