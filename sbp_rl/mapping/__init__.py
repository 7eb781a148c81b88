"""Offline mapping pipeline: scans, (x, y) datasets, map fitting, map files and queries.

Scan a scene from many poses (:func:`sample_views`, :func:`scan_scene`), turn the frames into the
mapping dataset (:func:`build_dataset`), fit per-scene maps and a shared decoder
(:func:`fit_maps`), save them (:func:`save_map`, :func:`save_decoder`; a folder of them is a
:class:`MapSet`), query them
(:func:`localize`) and draw them (:func:`pca_colors`, :func:`render_points_png`, :func:`write_ply`).
"""

from sbp_rl.mapping.dataset import MappingDataset, build_dataset
from sbp_rl.mapping.decoder_file import (
    DecoderFileError,
    DecoderMismatchError,
    load_decoder,
    save_decoder,
)
from sbp_rl.mapping.fit import FitResult, fit_maps, reconstruction_cosine
from sbp_rl.mapping.map_file import MapFileError, MapMismatchError, load_map, save_map
from sbp_rl.mapping.map_set import MAP_FILE, MapSet
from sbp_rl.mapping.query import VertexFeatures, decode_vertices, localize, vertex_similarity
from sbp_rl.mapping.scan import Scan, ViewPoses, object_positions, sample_views, scan_scene
from sbp_rl.mapping.visualize import pca_colors, render_points_png, similarity_colors, write_ply

__all__ = [
    "DecoderFileError",
    "DecoderMismatchError",
    "FitResult",
    "MAP_FILE",
    "MapFileError",
    "MapMismatchError",
    "MapSet",
    "MappingDataset",
    "Scan",
    "VertexFeatures",
    "ViewPoses",
    "build_dataset",
    "decode_vertices",
    "fit_maps",
    "load_decoder",
    "load_map",
    "localize",
    "object_positions",
    "pca_colors",
    "reconstruction_cosine",
    "render_points_png",
    "sample_views",
    "save_decoder",
    "save_map",
    "scan_scene",
    "similarity_colors",
    "vertex_similarity",
    "write_ply",
]
