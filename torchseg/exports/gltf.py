"""glTF export (binary ``.glb``): the segment meshes, animated by the segment motions.

Scene graph: a node ``model`` holds the tree; it turns the scene's z-up world into glTF's
y-up (a -90 degree turn about x; ``y_up=False`` leaves it out). Under it one node per
segment, named by ``Kinematics.identifiers()``, nested as the kinematic tree, each with its
segment mesh (vertices in reference-frame world coordinates, as FORMAT.md's
``segments/<id>.ply``) and a material of its own colour. Untouched by the animation the
nodes are identities: the reference pose. One animation ``motion`` has F keyframes, one
per frame at ``f * frame_time`` seconds, with a translation and a rotation channel per
segment node (linear interpolation): the node's transform relative to its parent node,
``T_parent(f)^-1 T_s(f)``, so that the composed world transform of every node is exactly
``T_s(f)``, whatever the joint residuals. The file is assembled with pygltflib.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pygltflib as gl
import torch
from kornia.geometry.conversions import rotation_matrix_to_quaternion

from ..errors import ConfigError, ShapeError, check_finite, check_shape
from ..kinematics import Kinematics
from ..motion import RigidMotion

#: Base colours (RGBA) given to the segments in turn (matplotlib's tab10).
PALETTE = (
    (0.122, 0.467, 0.706, 1.0), (1.0, 0.498, 0.055, 1.0), (0.173, 0.627, 0.173, 1.0), (0.839, 0.153, 0.157, 1.0),
    (0.580, 0.404, 0.741, 1.0), (0.549, 0.337, 0.294, 1.0), (0.890, 0.467, 0.761, 1.0), (0.498, 0.498, 0.498, 1.0),
    (0.737, 0.741, 0.133, 1.0), (0.090, 0.745, 0.812, 1.0),
)
#: glTF quaternion (x, y, z, w) of the -90 degree turn about x that takes z-up to y-up.
Z_UP_TO_Y_UP = (-math.sqrt(0.5), 0.0, 0.0, math.sqrt(0.5))


def to_glb(kin: Kinematics, motions: RigidMotion, meshes, frame_time: float = 1 / 30, y_up: bool = True) -> bytes:
    """The GLB bytes of the animated model.

    motions: batch (S, F), frame_f_from_ref, in the order of ``kin.ids``. meshes: (S,)
    trimesh-like objects (``vertices`` (V, 3), ``faces`` (T, 3)) at the reference frame in
    world coordinates; a mesh without faces gives a node without geometry.
    """
    S = len(kin.ids)
    check_shape("motions.t", motions.t, (S, None, 3))
    check_finite("motions.R", motions.R)
    check_finite("motions.t", motions.t)
    F = motions.batch_shape[1]
    if F < 1:
        raise ShapeError(f"motions: expected at least one frame, got batch shape {tuple(motions.batch_shape)}")
    meshes = list(meshes)
    if len(meshes) != S:
        raise ShapeError(f"meshes: expected {S} meshes (one per segment), got {len(meshes)}")
    if not (frame_time > 0 and math.isfinite(frame_time)):
        raise ConfigError(f"frame_time: expected a positive number of seconds, got {frame_time!r}")

    blob = _Blob()
    gltf = gl.GLTF2(asset=gl.Asset(generator="torchseg"), scene=0)
    names = kin.identifiers()
    for s in range(S):
        gltf.materials.append(gl.Material(
            name=names[s], doubleSided=True,
            pbrMetallicRoughness=gl.PbrMetallicRoughness(baseColorFactor=list(PALETTE[s % len(PALETTE)]),
                                                         metallicFactor=0.0, roughnessFactor=0.8)))
    mesh_of = [_add_mesh(gltf, blob, m, names[s], s) for s, m in enumerate(meshes)]

    local = _local_motions(kin, motions)  # (S, F, 4, 4) relative to the parent node
    quat = rotation_matrix_to_quaternion(torch.from_numpy(local[..., :3, :3]).contiguous())  # (S, F, 4) w, x, y, z
    quat = _continuous(quat[..., [1, 2, 3, 0]].numpy())  # glTF order x, y, z, w
    translation = local[..., :3, 3]

    gltf.nodes.append(gl.Node(name="model", rotation=list(Z_UP_TO_Y_UP) if y_up else None))
    node_of = {}
    for s in [kin.index(kin.root)] + [kin.index(j.child) for j in kin.joints]:  # parents first
        node_of[s] = len(gltf.nodes)
        gltf.nodes.append(gl.Node(name=names[s], mesh=mesh_of[s]))
    gltf.nodes[0].children = [node_of[kin.index(kin.root)]]
    for j in kin.joints:
        gltf.nodes[node_of[kin.index(j.parent)]].children.append(node_of[kin.index(j.child)])
    gltf.scenes.append(gl.Scene(name="torchseg", nodes=[0]))

    times = blob.accessor(gltf, np.arange(F, dtype=np.float32) * np.float32(frame_time), gl.SCALAR, bounds=True)
    animation = gl.Animation(name="motion")
    for s, node in node_of.items():
        for path, values, kind in (("translation", translation[s], gl.VEC3), ("rotation", quat[s], gl.VEC4)):
            animation.samplers.append(gl.AnimationSampler(
                input=times, output=blob.accessor(gltf, values.astype(np.float32), kind), interpolation=gl.ANIM_LINEAR))
            animation.channels.append(gl.AnimationChannel(
                sampler=len(animation.samplers) - 1, target=gl.AnimationChannelTarget(node=node, path=path)))
    gltf.animations.append(animation)

    data = blob.bytes()
    gltf.buffers.append(gl.Buffer(byteLength=len(data)))
    gltf.set_binary_blob(data)
    return b"".join(gltf.save_to_bytes())


def write_glb(path: str | Path, kin: Kinematics, motions: RigidMotion, meshes, **options) -> Path:
    """Write ``to_glb(kin, motions, meshes, **options)`` to ``path`` (e.g. ``run/model.glb``)."""
    path = Path(path)
    path.write_bytes(to_glb(kin, motions, meshes, **options))
    return path


def _local_motions(kin: Kinematics, motions: RigidMotion) -> np.ndarray:
    """(S, F, 4, 4) float64: each segment's motion relative to its parent's, T_p^-1 T_s (root: T_s)."""
    T = motions.to(dtype=torch.float64).matrix().detach().cpu().numpy()
    out = T.copy()
    for j in kin.joints:  # S - 1 joints, batched over frames
        out[kin.index(j.child)] = np.linalg.inv(T[kin.index(j.parent)]) @ T[kin.index(j.child)]
    return out


def _continuous(q: np.ndarray) -> np.ndarray:
    """Quaternions (S, F, 4) with signs flipped so that neighbouring frames agree (short-way interpolation)."""
    dot = (q[:, 1:] * q[:, :-1]).sum(-1)  # (S, F - 1)
    flips = np.cumprod(np.where(dot < 0, -1.0, 1.0), axis=1)
    return np.concatenate([q[:, :1], q[:, 1:] * flips[..., None]], axis=1)


def _add_mesh(gltf: gl.GLTF2, blob: _Blob, mesh, name: str, material: int) -> int | None:
    faces = np.asarray(mesh.faces, dtype=np.uint32).reshape(-1, 3)
    if faces.shape[0] == 0:
        return None
    vertices = np.asarray(mesh.vertices, dtype=np.float32).reshape(-1, 3)
    attributes = gl.Attributes(POSITION=blob.accessor(gltf, vertices, gl.VEC3, gl.ARRAY_BUFFER, bounds=True))
    normals = getattr(mesh, "vertex_normals", None)
    if normals is not None and len(normals) == len(vertices):
        attributes.NORMAL = blob.accessor(gltf, np.asarray(normals, dtype=np.float32), gl.VEC3, gl.ARRAY_BUFFER)
    indices = blob.accessor(gltf, faces.ravel(), gl.SCALAR, gl.ELEMENT_ARRAY_BUFFER)
    gltf.meshes.append(gl.Mesh(name=name, primitives=[
        gl.Primitive(attributes=attributes, indices=indices, material=material, mode=gl.TRIANGLES)]))
    return len(gltf.meshes) - 1


class _Blob:
    """The binary buffer, one 4-byte aligned buffer view per accessor."""

    def __init__(self):
        self.parts: list[bytes] = []
        self.size = 0

    def accessor(self, gltf: gl.GLTF2, array: np.ndarray, kind: str, target: int | None = None,
                 bounds: bool = False) -> int:
        data = np.ascontiguousarray(array).tobytes()
        gltf.bufferViews.append(gl.BufferView(buffer=0, byteOffset=self.size, byteLength=len(data), target=target))
        self.parts.append(data + b"\0" * (-len(data) % 4))
        self.size += len(self.parts[-1])
        flat = array.reshape(array.shape[0], -1)
        component = gl.UNSIGNED_INT if array.dtype == np.uint32 else gl.FLOAT
        gltf.accessors.append(gl.Accessor(
            bufferView=len(gltf.bufferViews) - 1, componentType=component, count=array.shape[0], type=kind,
            min=flat.min(0).tolist() if bounds else None, max=flat.max(0).tolist() if bounds else None))
        return len(gltf.accessors) - 1

    def bytes(self) -> bytes:
        return b"".join(self.parts)
