"""Voxel value maps: the workspace as a 100³ grid and the five VoxPoser map kinds.

Generated code works in voxel indices (integers 0..99 per axis), as VoxPoser's does:
a language model is better at "10 cm above the apple" in a fixed grid than at metres.
:class:`Workspace` converts between world metres and voxel indices; the parent builds
it from the sim's workspace bounds and gives the child only voxel-space data.

Map kinds and their meaning (defaults are what an empty map means):

- affordance (float32, 100³): > 0 where the movable should go; 0 elsewhere.
- avoidance  (float32, 100³): > 0 where it should keep away from; 0 elsewhere.
- gripper    (float32, 100³): 1 = open, 0 = closed, read at each waypoint; default open.
- rotation   (float32, 100³×4): end-effector quaternion (x, y, z, w) per voxel; default
  pointing down (the tabletop grasp).
- velocity   (float32, 100³): speed multiplier per voxel; default 1.

This module imports only numpy: the sandbox child imports it.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

GRID = 100
MAP_SHAPE = (GRID, GRID, GRID)
ROTATION_SHAPE = (GRID, GRID, GRID, 4)
#: Gripper pointing down: 180° about x, as (x, y, z, w).
DEFAULT_ROTATION = (1.0, 0.0, 0.0, 0.0)

MAP_KINDS = ("affordance", "avoidance", "gripper", "rotation", "velocity")


def map_shape(kind: str) -> tuple[int, ...]:
    if kind not in MAP_KINDS:
        raise ValueError(f"unknown map kind {kind!r}; expected one of {MAP_KINDS}")
    return ROTATION_SHAPE if kind == "rotation" else MAP_SHAPE


def empty_map(kind: str) -> np.ndarray:
    """A new map of ``kind`` holding its neutral value (see the module docstring)."""
    shape = map_shape(kind)
    if kind in ("affordance", "avoidance"):
        return np.zeros(shape, dtype=np.float32)
    if kind in ("gripper", "velocity"):
        return np.ones(shape, dtype=np.float32)
    rotation = np.empty(shape, dtype=np.float32)
    rotation[...] = np.asarray(DEFAULT_ROTATION, dtype=np.float32)
    return rotation


def validate_map(kind: str, value) -> np.ndarray:
    """The map as a float32 array of the right shape, or ValueError saying what is wrong."""
    if not isinstance(value, np.ndarray):
        raise ValueError(f"{kind} map must be a voxel map, got {type(value).__name__}")
    shape = map_shape(kind)
    if value.shape != shape:
        raise ValueError(f"{kind} map has shape {value.shape}, expected {shape}")
    if value.dtype.kind not in "fiub":
        raise ValueError(f"{kind} map has dtype {value.dtype}, expected numbers")
    out = np.asarray(value, dtype=np.float32)
    if not np.isfinite(out).all():
        raise ValueError(f"{kind} map contains NaN or infinity")
    return out


def clamp_index(value: float) -> int:
    return int(min(GRID - 1, max(0, round(float(value)))))


def set_voxel_by_radius(voxel_map: np.ndarray, center, radius_voxels: float, value: float) -> np.ndarray:
    """Set every voxel within ``radius_voxels`` of ``center`` to ``value`` (in place)."""
    if not isinstance(voxel_map, np.ndarray) or voxel_map.shape[:3] != MAP_SHAPE:
        raise ValueError("set_voxel_by_radius needs a voxel map as its first argument")
    cx, cy, cz = (float(c) for c in _xyz(center))
    r = max(0.0, float(radius_voxels))
    lo = [clamp_index(np.floor(c - r)) for c in (cx, cy, cz)]
    hi = [clamp_index(np.ceil(c + r)) + 1 for c in (cx, cy, cz)]
    xs, ys, zs = np.ogrid[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]]
    inside = (xs - cx) ** 2 + (ys - cy) ** 2 + (zs - cz) ** 2 <= r * r + 1e-9
    block = voxel_map[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]]
    block[inside] = value
    return voxel_map


def _xyz(point) -> tuple:
    values = tuple(point)
    if len(values) != 3:
        raise ValueError(f"a voxel position has 3 coordinates, got {len(values)}")
    return values


@dataclass(frozen=True)
class Workspace:
    """An axis-aligned box in world metres, cut into GRID voxels per axis."""

    low: tuple[float, float, float]
    high: tuple[float, float, float]

    def __post_init__(self):
        if any(hi <= lo for lo, hi in zip(self.low, self.high)):
            raise ValueError(f"workspace bounds are empty: low={self.low} high={self.high}")

    @property
    def voxel_size(self) -> np.ndarray:
        """Metres per voxel along x, y, z."""
        return (np.asarray(self.high) - np.asarray(self.low)) / GRID

    def to_voxel(self, point_m) -> tuple[int, int, int]:
        """Index of the voxel holding a world point (clamped into the grid)."""
        rel = (np.asarray(point_m, dtype=float) - np.asarray(self.low)) / self.voxel_size
        return tuple(clamp_index(np.floor(v)) for v in rel)  # type: ignore[return-value]

    def to_world(self, index) -> np.ndarray:
        """World position (metres) of a voxel's centre; accepts fractional indices and (N, 3)."""
        idx = np.asarray(index, dtype=float)
        return np.asarray(self.low) + (idx + 0.5) * self.voxel_size

    def cm_to_voxels(self, cm: float, axis: str | None = None) -> float:
        """How many voxels ``cm`` centimetres span (along an axis, or the mean over axes)."""
        size = self.voxel_size
        per_axis = {"x": size[0], "y": size[1], "z": size[2]}
        metres = per_axis[axis] if axis else float(np.mean(size))
        return float(cm) / 100.0 / metres
