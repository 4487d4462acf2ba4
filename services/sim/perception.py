"""Simulated RGB-D + segmentation cameras and the per-object point clouds VoxPoser needs.

Each camera renders colour, depth and a segmentation mask (body and link per pixel) with
PyBullet's CPU renderer. Depth is un-projected to world points through the inverse of
the camera's projection x view matrix, and the segmentation says which body (and which
robot link) every point belongs to. Points from all cameras are merged per label.

Rendering costs tens of milliseconds per camera (the Panda's meshes dominate), while the
planner asks for detections many times between two motions. :class:`Perception` therefore
caches the frames of one simulation state: the world bumps a state counter whenever
physics steps, and a new render happens only when the counter moved.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
import pybullet as pb

from schemas.sim import WorkspaceGrid


@dataclass(frozen=True)
class CameraSpec:
    name: str
    eye: tuple[float, float, float]
    target: tuple[float, float, float]
    up: tuple[float, float, float] = (0.0, 0.0, 1.0)
    fov_deg: float = 55.0


#: Front, two shoulders and overhead, looking at the middle of the placement region, as
#: RLBench's front/left_shoulder/right_shoulder/overhead cameras do. Between them every
#: side of an object on the table is seen by some camera.
DEFAULT_CAMERAS = (
    CameraSpec("front", eye=(1.1, 0.0, 0.5), target=(0.5, 0.0, 0.03), fov_deg=45.0),
    CameraSpec("left_shoulder", eye=(0.55, 0.65, 0.5), target=(0.5, 0.0, 0.03), fov_deg=50.0),
    CameraSpec("right_shoulder", eye=(0.55, -0.65, 0.5), target=(0.5, 0.0, 0.03), fov_deg=50.0),
    CameraSpec("overhead", eye=(0.5, 0.0, 0.95), target=(0.5, 0.0, 0.0), up=(1.0, 0.0, 0.0),
               fov_deg=40.0),
)

NEAR, FAR = 0.1, 2.5


@dataclass
class CameraFrame:
    """One rendered view: images for people (Rerun) and the matrices to un-project them."""

    camera: CameraSpec
    rgb: np.ndarray            # (H, W, 3) uint8
    depth_m: np.ndarray        # (H, W) float32, metres along the view axis; inf = nothing
    segmentation: np.ndarray   # (H, W) int32, PyBullet's body + ((link + 1) << 24); -1 = none
    view: np.ndarray           # 4x4, world -> camera (OpenGL convention)
    projection: np.ndarray     # 4x4
    world_points: np.ndarray   # (H*W, 3) float32, NaN where nothing was hit


@dataclass
class Frames:
    state_version: int
    cameras: list[CameraFrame]
    render_seconds: float
    #: label -> (N, 3) float32 points, merged over cameras. Filled by :meth:`Perception.frames`.
    points: dict[str, np.ndarray] = field(default_factory=dict)
    #: Derived answers of this state (the world memoises detections here), so asking
    #: again before anything moves costs nothing.
    memo: dict = field(default_factory=dict)


def _gl_matrix(flat) -> np.ndarray:
    # PyBullet returns OpenGL's column-major 16-tuples.
    return np.asarray(flat, dtype=np.float64).reshape(4, 4).T


def render(client: int, camera: CameraSpec, width: int, height: int) -> CameraFrame:
    view_flat = pb.computeViewMatrix(camera.eye, camera.target, camera.up, physicsClientId=client)
    proj_flat = pb.computeProjectionMatrixFOV(camera.fov_deg, width / height, NEAR, FAR,
                                              physicsClientId=client)
    _, _, rgba, depth_buffer, seg = pb.getCameraImage(
        width, height, view_flat, proj_flat, renderer=pb.ER_TINY_RENDERER,
        flags=pb.ER_SEGMENTATION_MASK_OBJECT_AND_LINKINDEX, physicsClientId=client)
    rgba = np.asarray(rgba, dtype=np.uint8).reshape(height, width, 4)
    depth_buffer = np.asarray(depth_buffer, dtype=np.float64).reshape(height, width)
    seg = np.asarray(seg, dtype=np.int64).reshape(height, width)
    view, proj = _gl_matrix(view_flat), _gl_matrix(proj_flat)

    # Un-project every pixel: NDC (x, y, z) -> world through inv(P V). PyBullet's CPU
    # renderer samples pixel (u, v) at NDC (2u/W - 1, 1 - 2(v+1)/H): not the pixel
    # centre. Measured: with these offsets points lie on the true surfaces (median
    # error 0 mm); with centres (+0.5) they float 1.5-2 mm off them.
    xs = (2.0 * np.arange(width) / width) - 1.0
    ys = 1.0 - (2.0 * (np.arange(height) + 1.0) / height)
    ndc_x, ndc_y = np.meshgrid(xs, ys)
    ndc = np.stack([ndc_x, ndc_y, 2.0 * depth_buffer - 1.0, np.ones_like(ndc_x)], axis=-1)
    world = ndc.reshape(-1, 4) @ np.linalg.inv(proj @ view).T
    world = world[:, :3] / world[:, 3:4]
    hit = (depth_buffer.reshape(-1) < 1.0) & (seg.reshape(-1) >= 0)
    world[~hit] = np.nan
    depth_m = FAR * NEAR / (FAR - (FAR - NEAR) * depth_buffer)
    depth_m[depth_buffer >= 1.0] = np.inf
    return CameraFrame(camera=camera, rgb=rgba[..., :3].copy(), depth_m=depth_m.astype(np.float32),
                       segmentation=seg.astype(np.int32), view=view, projection=proj,
                       world_points=world.astype(np.float32))


def split_segmentation(seg: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(body id, link index) per pixel from PyBullet's packed mask (link -1 = base)."""
    seg = seg.astype(np.int64)
    body = np.where(seg >= 0, seg & ((1 << 24) - 1), -1)
    link = np.where(seg >= 0, (seg >> 24) - 1, -2)
    return body, link


class Perception:
    """Renders the cameras once per simulation state and answers per-label point clouds.

    ``labeller(body, link) -> label or None`` maps a segmented pixel to a name ("apple",
    "gripper", "table"); unlabelled pixels (robot arm links) are dropped.
    """

    def __init__(self, client: int, cameras=DEFAULT_CAMERAS, width: int = 160, height: int = 120):
        if width < 16 or height < 16 or width > 1024 or height > 1024:
            raise ValueError(f"camera resolution {width}x{height} must be within 16..1024")
        self.client = client
        self.cameras = tuple(cameras)
        self.width, self.height = width, height
        self._cache: Frames | None = None

    def invalidate(self) -> None:
        self._cache = None

    def frames(self, state_version: int, labeller) -> tuple[Frames, bool]:
        """The frames of this state, and whether they were rendered just now."""
        if self._cache is not None and self._cache.state_version == state_version:
            return self._cache, False
        start = time.perf_counter()
        views = [render(self.client, cam, self.width, self.height) for cam in self.cameras]
        frames = Frames(state_version=state_version, cameras=views, render_seconds=0.0)
        per_label: dict[str, list[np.ndarray]] = {}
        for view in views:
            packed = view.segmentation.reshape(-1)
            valid = ~np.isnan(view.world_points[:, 0])
            packed, pts = packed[valid], view.world_points[valid]
            # A handful of distinct (body, link) values per image: group by the packed id.
            keys, inverse = np.unique(packed, return_inverse=True)
            bodies, links = split_segmentation(keys)
            for k, (b, link) in enumerate(zip(bodies, links)):
                label = labeller(int(b), int(link))
                if label is not None:
                    per_label.setdefault(label, []).append(pts[inverse.reshape(-1) == k])
        frames.points = {label: np.concatenate(chunks) for label, chunks in per_label.items()}
        frames.render_seconds = time.perf_counter() - start
        self._cache = frames
        return frames, True


# --- what a point cloud says -------------------------------------------------------
def subsample(points: np.ndarray, max_points: int) -> np.ndarray:
    """At most ``max_points`` points, evenly strided so the same cloud gives the same subset."""
    if max_points <= 0:
        return points[:0]
    if len(points) <= max_points:
        return points
    idx = np.linspace(0, len(points) - 1, max_points).round().astype(np.int64)
    return points[idx]


def occupancy(points: np.ndarray, grid: WorkspaceGrid) -> np.ndarray:
    """Unique (i, j, k) voxels of the points that lie inside the workspace."""
    lo = np.asarray(grid.bounds_min)
    hi = np.asarray(grid.bounds_max)
    n = np.asarray(grid.voxels)
    inside = np.all((points >= lo) & (points < hi), axis=1)
    idx = np.floor((points[inside] - lo) / ((hi - lo) / n)).astype(np.int64)
    idx = np.clip(idx, 0, n - 1)
    # unique() on one flat index is far faster than unique(axis=0) on rows.
    flat = np.unique(np.ravel_multi_index(idx.T, tuple(n)))
    return np.stack(np.unravel_index(flat, tuple(n)), axis=1)


def grasp_yaw(points: np.ndarray, min_elongation: float = 1.25) -> float | None:
    """Gripper yaw for a top-down grasp across the object's narrow side, from its points.

    The principal axis of the upper half of the cloud in xy is the object's long side.
    A gripper with orientation Euler(pi, 0, yaw) closes its fingers along world
    (-sin yaw, cos yaw), perpendicular to the direction ``yaw`` points to, so the answer
    is the long axis' angle itself, wrapped into (-pi/2, pi/2]. Round footprints
    (spread ratio below ``min_elongation``) have no preferred yaw: None.
    """
    if len(points) < 8:
        return None
    z = points[:, 2]
    upper = points[z >= z.min() + 0.5 * (z.max() - z.min())]
    xy = upper[:, :2] - upper[:, :2].mean(axis=0)
    if len(xy) < 8:
        return None
    eigvals, eigvecs = np.linalg.eigh(np.cov(xy.T))
    if eigvals[0] <= 0 or math.sqrt(eigvals[1] / eigvals[0]) < min_elongation:
        return None
    major = eigvecs[:, 1]
    yaw = math.atan2(major[1], major[0])
    if yaw <= -math.pi / 2:
        yaw += math.pi
    elif yaw > math.pi / 2:
        yaw -= math.pi
    return yaw
