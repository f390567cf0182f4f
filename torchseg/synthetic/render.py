"""Exact silhouettes and observation visibility by ray casting (embree through trimesh).

A pixel is object when the ray through its centre (lens distortion included) hits the
mesh; rays are cast only inside the projected bounding box of the mesh.
"""

from __future__ import annotations

import numpy as np
import torch
import trimesh

from ..cameras import Cameras


def render_silhouettes(cameras: Cameras, meshes: list[trimesh.Trimesh], margin_px: int = 4) -> torch.Tensor:
    """Silhouettes (F, C, H, W) bool of one posed mesh per frame, (H, W) = cameras.image_size."""
    cams = cameras.to(dtype=torch.float64)
    H, W = cams.image_size
    F, C = len(meshes), len(cams)
    out = torch.zeros(F, C, H, W, dtype=torch.bool)
    centres = cams.centres().numpy()
    for f, mesh in enumerate(meshes):  # frames x cameras ray batches, each one embree call
        verts = torch.as_tensor(mesh.vertices, dtype=torch.float64)
        uv, depth = cams.project(verts)  # (C, V, 2)
        for c in range(C):
            w, h = cams.resolution[c]
            front = depth[c] > 0
            if not bool(front.any()):
                continue
            lo = torch.floor(uv[c][front].min(0).values).long() - margin_px
            hi = torch.ceil(uv[c][front].max(0).values).long() + margin_px
            u0, v0 = max(int(lo[0]), 0), max(int(lo[1]), 0)
            u1, v1 = min(int(hi[0]), w - 1), min(int(hi[1]), h - 1)
            if u1 < u0 or v1 < v0:
                continue
            vv, uu = torch.meshgrid(
                torch.arange(v0, v1 + 1, dtype=torch.float64), torch.arange(u0, u1 + 1, dtype=torch.float64),
                indexing="ij",
            )
            pix = torch.stack([uu.reshape(-1), vv.reshape(-1)], -1)
            dirs = cams.select([c]).pixel_rays(pix[None])[0].numpy()
            origins = np.broadcast_to(centres[c], dirs.shape)
            hit = mesh.ray.intersects_any(origins, dirs)
            out[f, c, v0 : v1 + 1, u0 : u1 + 1] = torch.from_numpy(hit.reshape(vv.shape))
    return out


def visible_from(cameras: Cameras, mesh: trimesh.Trimesh, points: np.ndarray, normals: np.ndarray | None = None,
                 max_incidence_deg: float = 70.0, tolerance: float = 1e-3) -> np.ndarray:
    """Whether each surface point (N, 3) is the first hit from each camera: (C, N) bool.

    Also requires positive depth, a projection inside the image and, given the surface
    ``normals`` (N, 3), a viewing angle within ``max_incidence_deg`` of the normal: a
    marker seen edge-on is not detected (and would sit on the silhouette's outline).
    """
    cams = cameras.to(dtype=torch.float64)
    P = torch.as_tensor(points, dtype=torch.float64)
    uv, depth = cams.project(P)
    ok = ((depth > 0) & cams.in_image(uv)).numpy()
    centres = cams.centres().numpy()
    C, N = ok.shape
    origins = np.repeat(centres, N, axis=0)
    rays = np.tile(points, (C, 1)) - origins
    dist = np.linalg.norm(rays, axis=1)
    dirs = rays / dist[:, None]
    loc, index_ray, _ = mesh.ray.intersects_location(origins, dirs, multiple_hits=False)
    first = np.full(C * N, np.inf)
    first[index_ray] = np.linalg.norm(loc - origins[index_ray], axis=1)
    unoccluded = (first >= dist - tolerance).reshape(C, N)
    if normals is not None:
        facing = -(dirs.reshape(C, N, 3) * normals[None]).sum(-1) > np.cos(np.deg2rad(max_incidence_deg))
        unoccluded &= facing
    return ok & unoccluded
