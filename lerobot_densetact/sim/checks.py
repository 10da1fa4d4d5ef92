"""The simulator's argument checks: a bad material, layer count, size or rate fails at once with a
ValueError that says what is allowed, before any physics runs."""

from __future__ import annotations

import math

import numpy as np

from lerobot_densetact.constants import MAX_LAYERS

from .materials import MATERIALS, Material


def check_material(material: str | Material) -> Material:
    """The :class:`Material` named ``material`` (a :class:`Material` itself passes through)."""
    if isinstance(material, Material):
        return material
    if not isinstance(material, str) or material not in MATERIALS:
        raise ValueError(f"unknown material {material!r}; allowed: {sorted(MATERIALS)}")
    return MATERIALS[material]


def check_layers(layers: int) -> None:
    if isinstance(layers, bool) or not isinstance(layers, int | np.integer) or not 0 <= layers <= MAX_LAYERS:
        raise ValueError(f"layers must be an integer from 0 to {MAX_LAYERS}, got {layers!r}")


def check_positive(name: str, value: float, minimum: float = 0.0) -> None:
    ok = isinstance(value, int | float | np.integer | np.floating) and not isinstance(value, bool)
    if not ok or not math.isfinite(value) or value <= 0 or value < minimum:
        limit = f">= {minimum:g}" if minimum > 0 else "> 0"
        raise ValueError(f"{name} must be a finite number {limit}, got {value!r}")


def check_resolution(width: int, height: int) -> None:
    for name, v in (("width", width), ("height", height)):
        if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 16:
            raise ValueError(f"{name} must be an integer >= 16 pixels (default 1024x768), got {v!r}")
