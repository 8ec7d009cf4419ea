"""A minimal glTF 2.0 binary (GLB) reader and skinning, on the light install (json, struct, numpy, OpenCV).

Enough for a skinned, animated, textured mesh such as the Khronos sample ``CesiumMan.glb``:
accessors (every componentType, ``normalized``, interleaved ``byteStride``), the embedded
image (decoded by ``viewsynth.imageio.decode_image``), node transforms (``matrix`` or TRS), animation sampling
(LINEAR: translation/scale lerp, rotation slerp; STEP; CUBICSPLINE) and linear-blend skinning.

Convention (glTF 2.0 specification):
    Matrices are 4 x 4 float64 acting on column vectors (``X' = M @ X``); the file stores them
    column-major. A node's local matrix is ``T @ R @ S``; its global matrix is
    ``global(parent) @ local``. Quaternions are ``(x, y, z, w)``. The joint matrix of joint j of
    a skin used by mesh node m is ``inverse(global(m)) @ global(joint_j) @ inverseBindMatrix_j``:
    it maps a bind-pose vertex (the mesh's POSITION, in the mesh node's frame) to the posed
    vertex in the same frame; ``global(m)`` then places it in the scene.
"""

from __future__ import annotations

import json
import os
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from viewsynth.imageio import ImageReadError, decode_image

GLB_MAGIC = 0x46546C67            # b"glTF"
CHUNK_JSON = 0x4E4F534A
CHUNK_BIN = 0x004E4942
_COMPONENT_DTYPES = {5120: np.int8, 5121: np.uint8, 5122: np.int16, 5123: np.uint16, 5125: np.uint32, 5126: np.float32}
# Normalized integers map to [0, 1] (unsigned) or [-1, 1] (signed, clamped): glTF 2.0 section 3.11.
_NORMALIZE_DIVISOR = {5120: 127.0, 5121: 255.0, 5122: 32767.0, 5123: 65535.0}
_TYPE_COMPONENTS = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}


@dataclass(frozen=True)
class Glb:
    """A parsed GLB: its JSON document and its binary chunk."""

    doc: dict
    bin: bytes

    @property
    def nodes(self) -> list[dict]:
        return self.doc.get("nodes", [])


def read_glb(path: str | os.PathLike) -> Glb:
    """Parse a GLB file (header, JSON chunk, optional BIN chunk).

    Raises:
        ValueError: not a glTF 2.0 binary, or a truncated chunk.
    """
    data = Path(path).read_bytes()
    if len(data) < 20:
        raise ValueError(f"{path}: too short for a GLB")
    magic, version, length = struct.unpack_from("<III", data, 0)
    if magic != GLB_MAGIC or version != 2:
        raise ValueError(f"{path}: not a glTF 2.0 binary (magic {magic:#x}, version {version})")
    if length > len(data):
        raise ValueError(f"{path}: header says {length} bytes, file has {len(data)}")
    doc, binary, pos = None, b"", 12
    while pos + 8 <= length:
        chunk_len, chunk_type = struct.unpack_from("<II", data, pos)
        body = data[pos + 8:pos + 8 + chunk_len]
        if len(body) != chunk_len:
            raise ValueError(f"{path}: truncated chunk at byte {pos}")
        if chunk_type == CHUNK_JSON:
            doc = json.loads(body.decode("utf-8"))
        elif chunk_type == CHUNK_BIN and not binary:
            binary = body
        pos += 8 + chunk_len + (-chunk_len % 4)
    if doc is None:
        raise ValueError(f"{path}: no JSON chunk")
    return Glb(doc, binary)


def read_accessor(glb: Glb, index: int) -> np.ndarray:
    """An accessor's elements as an array.

    Returns:
        (count, n_components) float32 for float or ``normalized`` accessors (normalized
        integers mapped to [0, 1] / [-1, 1]), the integer dtype otherwise; SCALAR accessors
        are (count,); MAT4 accessors are (count, 4, 4) in the usual row/column order (the file's
        column-major storage transposed).

    Raises:
        ValueError: a sparse accessor, an unknown componentType or type, or data out of the buffer.
    """
    acc = glb.doc["accessors"][index]
    if "sparse" in acc:
        raise ValueError(f"accessor {index}: sparse accessors are not supported")
    ctype, atype, count = acc["componentType"], acc["type"], int(acc["count"])
    if ctype not in _COMPONENT_DTYPES or atype not in _TYPE_COMPONENTS:
        raise ValueError(f"accessor {index}: unsupported componentType {ctype} or type {atype}")
    dtype = np.dtype(_COMPONENT_DTYPES[ctype]).newbyteorder("<")
    n_comp = _TYPE_COMPONENTS[atype]
    if atype in ("MAT2", "MAT3") and dtype.itemsize < 4:
        raise ValueError(f"accessor {index}: padded {atype} columns of 1- or 2-byte components are not supported")
    if "bufferView" not in acc:
        out = np.zeros((count, n_comp), dtype)          # glTF: no bufferView means all zeros
    else:
        view = glb.doc["bufferViews"][acc["bufferView"]]
        if view.get("buffer", 0) != 0:
            raise ValueError(f"accessor {index}: only the GLB's own buffer 0 is supported")
        elem_bytes = n_comp * dtype.itemsize
        stride = int(view.get("byteStride") or elem_bytes)
        offset = int(view.get("byteOffset", 0)) + int(acc.get("byteOffset", 0))
        end = offset + (count - 1) * stride + elem_bytes if count else offset
        if end > int(view.get("byteOffset", 0)) + int(view["byteLength"]) or end > len(glb.bin):
            raise ValueError(f"accessor {index}: reads past its bufferView or the binary chunk")
        out = np.ndarray((count, n_comp), dtype=dtype, buffer=glb.bin, offset=offset,
                         strides=(stride, dtype.itemsize)).copy()
    if acc.get("normalized", False):
        if ctype not in _NORMALIZE_DIVISOR:
            raise ValueError(f"accessor {index}: normalized needs an integer componentType, got {ctype}")
        out = np.maximum(out.astype(np.float32) / np.float32(_NORMALIZE_DIVISOR[ctype]), np.float32(-1.0))
    if atype == "SCALAR":
        return out[:, 0]
    if atype == "MAT4":
        return np.ascontiguousarray(out.reshape(count, 4, 4).transpose(0, 2, 1))
    return out


def read_image_rgb(glb: Glb, index: int) -> np.ndarray:
    """An embedded image (``images[index].bufferView``) decoded by OpenCV: (H, W, 3) uint8 RGB."""
    img = glb.doc["images"][index]
    if "bufferView" not in img:
        raise ValueError(f"image {index}: only images embedded in the GLB's buffer are supported")
    view = glb.doc["bufferViews"][img["bufferView"]]
    start = int(view.get("byteOffset", 0))
    raw = glb.bin[start:start + int(view["byteLength"])]
    try:
        return decode_image(raw)
    except ImageReadError:
        raise ValueError(f"image {index}: OpenCV cannot decode its {img.get('mimeType', 'data')}") from None


# --- transforms ----------------------------------------------------------------------------

def quat_to_matrix(q_xyzw: np.ndarray) -> np.ndarray:
    """(..., 4) quaternions (x, y, z, w), normalised here -> (..., 3, 3) rotation matrices."""
    q = np.asarray(q_xyzw, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = np.moveaxis(q, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def trs_matrix(translation=(0.0, 0.0, 0.0), rotation_xyzw=(0.0, 0.0, 0.0, 1.0), scale=(1.0, 1.0, 1.0)) -> np.ndarray:
    """(4, 4) ``T @ R @ S``."""
    M = np.eye(4)
    M[:3, :3] = quat_to_matrix(rotation_xyzw) * np.asarray(scale, dtype=np.float64)[None, :]
    M[:3, 3] = translation
    return M


def rest_trs(node: dict) -> dict[str, np.ndarray] | None:
    """A node's rest TRS (``translation``, ``rotation``, ``scale``), None when it has a ``matrix``."""
    if "matrix" in node:
        return None
    return {"translation": np.asarray(node.get("translation", (0.0, 0.0, 0.0)), dtype=np.float64),
            "rotation": np.asarray(node.get("rotation", (0.0, 0.0, 0.0, 1.0)), dtype=np.float64),
            "scale": np.asarray(node.get("scale", (1.0, 1.0, 1.0)), dtype=np.float64)}


def local_matrices(nodes: list[dict], overrides: dict[int, dict[str, np.ndarray]] | None = None) -> np.ndarray:
    """(N, 4, 4) local matrices: ``matrix`` or ``T @ R @ S``, with animated TRS paths from ``overrides``.

    Args:
        nodes: the document's nodes.
        overrides: {node index: {"translation" | "rotation" | "scale": value}}; glTF forbids
            animating a node that has a ``matrix``.
    """
    out = np.empty((len(nodes), 4, 4))
    for i, node in enumerate(nodes):
        trs = rest_trs(node)
        if trs is None:
            if overrides and i in overrides:
                raise ValueError(f"node {i}: a node with a matrix cannot be animated")
            out[i] = np.asarray(node["matrix"], dtype=np.float64).reshape(4, 4).T
            continue
        if overrides and i in overrides:
            trs = {**trs, **overrides[i]}
        out[i] = trs_matrix(trs["translation"], trs["rotation"], trs["scale"])
    return out


def global_matrices(nodes: list[dict], local: np.ndarray) -> np.ndarray:
    """(N, 4, 4) global matrices ``global(parent) @ local`` from (N, 4, 4) local ones (roots: local)."""
    parent = np.full(len(nodes), -1)
    for i, node in enumerate(nodes):
        for c in node.get("children", []):
            parent[c] = i
    out = np.full_like(local, np.nan)

    def resolve(i: int) -> np.ndarray:
        if np.isnan(out[i, 0, 0]):
            out[i] = local[i] if parent[i] < 0 else resolve(int(parent[i])) @ local[i]
        return out[i]

    for i in range(len(nodes)):
        resolve(i)
    return out


def joint_matrices(global_m: np.ndarray, mesh_node: int, joints: list[int], inverse_bind: np.ndarray,
                   mesh_node_inverse: bool = True) -> np.ndarray:
    """(J, 4, 4) skinning matrices ``inverse(global(mesh_node)) @ global(joint) @ inverseBindMatrix``.

    Args:
        global_m: (N, 4, 4) node global matrices.
        mesh_node: index of the node that holds the skinned mesh.
        joints: the skin's joint node indices (J,).
        inverse_bind: (J, 4, 4) the skin's inverse bind matrices.
        mesh_node_inverse: False leaves out ``inverse(global(mesh_node))`` (a common mistake,
            kept for the test that shows it matters).
    """
    m = global_m[np.asarray(joints)] @ inverse_bind
    return np.linalg.inv(global_m[mesh_node]) @ m if mesh_node_inverse else m


def skin_vertices(positions: np.ndarray, joints: np.ndarray, weights: np.ndarray, joint_m: np.ndarray) -> np.ndarray:
    """Linear-blend skinning: ``sum_k w_k * joint_m[j_k] @ [p, 1]``.

    Args:
        positions: (V, 3) bind-pose positions (mesh node frame).
        joints: (V, 4) joint indices into ``joint_m``.
        weights: (V, 4) weights (renormalised here to sum to 1).
        joint_m: (J, 4, 4) joint matrices.

    Returns:
        (V, 3) float64 posed positions in the mesh node's frame.
    """
    w = np.asarray(weights, dtype=np.float64)
    w = w / w.sum(axis=1, keepdims=True)
    blend = np.einsum("vk,vkij->vij", w, joint_m[np.asarray(joints, dtype=np.intp)])       # (V, 4, 4)
    p = np.asarray(positions, dtype=np.float64)
    return np.einsum("vij,vj->vi", blend[:, :3, :3], p) + blend[:, :3, 3]


# --- animation -----------------------------------------------------------------------------

def slerp(q0: np.ndarray, q1: np.ndarray, u: float) -> np.ndarray:
    """Spherical linear interpolation of unit quaternions (x, y, z, w) along the shorter arc."""
    q0 = np.asarray(q0, dtype=np.float64)
    q1 = np.asarray(q1, dtype=np.float64)
    d = float(q0 @ q1)
    if d < 0.0:
        q1, d = -q1, -d
    if d > 1.0 - 1e-9:                               # nearly equal (< 9e-5 rad): lerp is exact to 1e-13
        q = q0 + u * (q1 - q0)
        return q / np.linalg.norm(q)
    theta = np.arccos(min(d, 1.0))
    s = np.sin(theta)
    return (np.sin((1 - u) * theta) / s) * q0 + (np.sin(u * theta) / s) * q1


@dataclass(frozen=True)
class Channel:
    """One animation channel: a node's path sampled at key times."""

    node: int
    path: str                      # "translation" | "rotation" | "scale"
    times_s: np.ndarray            # (K,) increasing key times, seconds
    values: np.ndarray             # (K, C), or (3K, C) for CUBICSPLINE (in-tangent, value, out-tangent)
    interpolation: str             # "LINEAR" | "STEP" | "CUBICSPLINE"

    def sample(self, t_s: float) -> np.ndarray:
        """The path's value at ``t_s`` (clamped to the keys' range), (C,) float64."""
        times = self.times_s
        vals = self.values.astype(np.float64)
        cubic = self.interpolation == "CUBICSPLINE"
        key = (lambda k: vals[3 * k + 1]) if cubic else (lambda k: vals[k])
        if t_s <= times[0] or len(times) == 1:
            return key(0)
        if t_s >= times[-1]:
            return key(len(times) - 1)
        k = int(np.searchsorted(times, t_s, side="right")) - 1
        dt = float(times[k + 1] - times[k])
        u = (t_s - float(times[k])) / dt
        if self.interpolation == "STEP":
            return key(k)
        if cubic:
            p0, m0 = vals[3 * k + 1], dt * vals[3 * k + 2]
            p1, m1 = vals[3 * (k + 1) + 1], dt * vals[3 * (k + 1)]
            u2, u3 = u * u, u * u * u
            v = (2 * u3 - 3 * u2 + 1) * p0 + (u3 - 2 * u2 + u) * m0 + (-2 * u3 + 3 * u2) * p1 + (u3 - u2) * m1
            return v / np.linalg.norm(v) if self.path == "rotation" else v
        if self.interpolation != "LINEAR":
            raise ValueError(f"unknown interpolation {self.interpolation!r}")
        if self.path == "rotation":
            return slerp(vals[k], vals[k + 1], u)
        return (1 - u) * vals[k] + u * vals[k + 1]


def read_animation(glb: Glb, index: int = 0) -> list[Channel]:
    """The channels of ``animations[index]`` that animate translation, rotation or scale."""
    anim = glb.doc["animations"][index]
    out = []
    for ch in anim["channels"]:
        target = ch["target"]
        if target.get("path") not in ("translation", "rotation", "scale") or "node" not in target:
            continue                                 # morph-target weights: not used here
        s = anim["samplers"][ch["sampler"]]
        interp = s.get("interpolation", "LINEAR")
        if interp not in ("LINEAR", "STEP", "CUBICSPLINE"):
            raise ValueError(f"animation {index}: unknown interpolation {interp!r}")
        times = read_accessor(glb, s["input"]).astype(np.float64)
        values = read_accessor(glb, s["output"])
        values = values.reshape(len(values), -1)
        out.append(Channel(int(target["node"]), target["path"], times, values, interp))
    return out


def sample_animation(channels: list[Channel], t_s: float) -> dict[int, dict[str, np.ndarray]]:
    """{node: {path: value}} of every channel at ``t_s`` (the ``overrides`` of ``local_matrices``)."""
    out: dict[int, dict[str, np.ndarray]] = {}
    for ch in channels:
        out.setdefault(ch.node, {})[ch.path] = ch.sample(t_s)
    return out
