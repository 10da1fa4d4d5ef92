"""Tactile image processing: optical flow and the sensor's field of view (plain numpy/OpenCV)."""

from .flow import (
    DEFAULT_FLOW_METHOD,
    FAITHFUL_FLOW_METHOD,
    FLOW_METHODS,
    PAPER_FARNEBACK_PARAMS,
    POOLED_SIZE,
    REFERENCE_SIZE,
    FlowComputer,
    FlowMethod,
    flow_sequence,
    get_flow_method,
    iter_flow,
    native_gray,
    polar_to_vectors,
    pool_vectors,
    pooled_flow,
    to_gray,
    vectors_to_polar,
)
from .fov import find_fov
from .mask import FieldOfView, apply_mask, circular_mask, crop_square, default_fov

__all__ = [
    "DEFAULT_FLOW_METHOD",
    "FAITHFUL_FLOW_METHOD",
    "FLOW_METHODS",
    "PAPER_FARNEBACK_PARAMS",
    "POOLED_SIZE",
    "REFERENCE_SIZE",
    "FieldOfView",
    "FlowComputer",
    "FlowMethod",
    "apply_mask",
    "circular_mask",
    "crop_square",
    "default_fov",
    "find_fov",
    "flow_sequence",
    "get_flow_method",
    "iter_flow",
    "native_gray",
    "polar_to_vectors",
    "pool_vectors",
    "pooled_flow",
    "to_gray",
    "vectors_to_polar",
]
