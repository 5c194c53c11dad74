"""Colours, colour bars and scene geometry helpers of the app (no state)."""

from __future__ import annotations

import json
import struct

import cv2
import numpy as np

M_PER_MM = 1e-3  # mm -> m for the scene

#: The occlusion timeline's colours, one per :data:`app.session.OCCLUSION_CODES`.
OCCLUSION_RGB = np.array([(40, 170, 60), (200, 200, 200), (220, 30, 30), (245, 150, 40), (200, 0, 200)], np.uint8)

TIMELINE_ROW_PX = 4                          # image rows per marker

#: In playback the panel's camera images are sent every this many frames, and those on the scene's
#: camera frusta (small in the view) every FRUSTUM_EVERY frames; all frames when scrubbing.
IMAGE_EVERY = 2
FRUSTUM_EVERY = 6
TIMELINE_H_MM = 40.0                         # the timeline's height in the scene (its width: the membrane's diameter)


def band_colors(n: int) -> list[tuple[int, int, int]]:
    """A perceptually ordered blue - white - red ramp (deflection) sampled at n bands."""
    out = []
    for i in range(n):
        s = i / (n - 1)
        if s < 0.5:
            a = s / 0.5
            c = (40 + a * 200, 90 + a * 150, 200 + a * 45)
        else:
            a = (s - 0.5) / 0.5
            c = (240 - a * 20, 240 - a * 180, 245 - a * 200)
        out.append(tuple(int(v) for v in c))
    return out


#: Colour maps (256 entries): diverging (blue - white - red) for the deflection, sequential
#: (pale yellow - orange - dark red) for sigma and errors.
DIVERGING = np.array(band_colors(256), np.uint8)
SEQUENTIAL = np.array([(255 - 40 * s, 250 - 200 * s ** 0.8, 210 - 190 * s) for s in np.linspace(0, 1, 256)],
                       np.uint8)


def colorbar(cmap: np.ndarray, lo: float, hi: float, label: str, width: int = 300) -> np.ndarray:
    """A colour bar image: the map's gradient with the ends, the middle and the unit written."""
    img = np.full((54, width, 3), 255, np.uint8)
    ramp = cmap[np.linspace(0, 255, width - 20).astype(int)]
    img[4:22, 10:width - 10] = ramp[None]
    for frac, val in ((0.0, lo), (0.5, 0.5 * (lo + hi)), (1.0, hi)):
        text = f"{val:+.2f}" if lo < 0 else f"{val:.2f}"
        x = int(10 + frac * (width - 20))
        (tw, _), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 0.4, 1)
        cv2.putText(img, text, (int(np.clip(x - tw / 2, 0, width - tw)), 36), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                    (20, 20, 20), 1, cv2.LINE_AA)
    cv2.putText(img, label, (10, 50), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (60, 60, 60), 1, cv2.LINE_AA)
    return img


def set_points(handle, points: np.ndarray) -> None:
    """A point cloud's points, not re-sent when it was empty and stays empty (most frames have no
    rejected marker and no B: each property update costs about 0.1 ms of serialisation)."""
    if points.shape[0] == 0 and handle.points.shape[0] == 0:
        return
    handle.points = points


def rot_to_wxyz(R: np.ndarray) -> tuple[float, float, float, float]:
    """Quaternion (w, x, y, z) of a rotation matrix."""
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(R).as_quat()
    return (float(w), float(x), float(y), float(z))


def glb_mesh(vertices: np.ndarray, faces: np.ndarray, rgba: np.ndarray) -> bytes:
    """A binary glTF 2.0 (GLB) of one triangle mesh with a colour per vertex: what
    ``trimesh.Trimesh(vertices, faces, vertex_colors=rgba).export(file_type="glb")`` writes
    (indices, positions, normalised 8-bit RGBA), assembled directly. The live app re-sends its
    membrane every frame, and trimesh's exporter took 0.5 ms of the 3 ms a frame may cost."""
    v = np.ascontiguousarray(vertices, dtype="<f4")
    f = np.ascontiguousarray(faces, dtype="<u4")
    c = np.ascontiguousarray(rgba, dtype=np.uint8)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3 or c.shape != (v.shape[0], 4):
        raise ValueError(f"glb_mesh: vertices (V, 3), faces (T, 3), rgba (V, 4); got {v.shape}, {f.shape}, {c.shape}")
    if f.size and (f.max() >= v.shape[0]):
        raise ValueError(f"glb_mesh: a face refers to vertex {int(f.max())} of {v.shape[0]}")
    parts = (f.tobytes(), v.tobytes(), c.tobytes())    # each a multiple of 4 bytes long
    offsets = np.cumsum([0] + [len(p) for p in parts])
    doc = {
        "asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0}],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 1, "COLOR_0": 2}, "indices": 0, "mode": 4}]}],
        "buffers": [{"byteLength": int(offsets[-1])}],
        "bufferViews": [{"buffer": 0, "byteOffset": int(offsets[i]), "byteLength": len(p)} for i, p in enumerate(parts)],
        "accessors": [
            {"bufferView": 0, "componentType": 5125, "type": "SCALAR", "count": int(f.size)},
            {"bufferView": 1, "componentType": 5126, "type": "VEC3", "count": int(v.shape[0]),
             # glTF requires a position accessor's bounds
             "min": v.min(axis=0).tolist() if v.size else [0.0] * 3, "max": v.max(axis=0).tolist() if v.size else [0.0] * 3},
            {"bufferView": 2, "componentType": 5121, "normalized": True, "type": "VEC4", "count": int(v.shape[0])}],
    }
    js = json.dumps(doc, separators=(",", ":")).encode()
    js += b" " * (-len(js) % 4)
    binary = b"".join(parts)
    total = 12 + 8 + len(js) + 8 + len(binary)
    return b"".join((struct.pack("<4sII", b"glTF", 2, total), struct.pack("<I4s", len(js), b"JSON"), js,
                     struct.pack("<I4s", len(binary), b"BIN\x00"), binary))
