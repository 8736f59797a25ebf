"""`RUN/mesh.glb`: the recovered object as a glTF 2.0 binary with PBR materials, for Blender,
three.js and other viewers.

What it holds: one mesh (positions, smooth normals, the atlas UVs, uint32 indices; +Y up as
the run's world) and one material:

- `baseColorTexture` (sRGB PNG): the albedo divided by (1 − specular weight), clamped to 1 —
  glTF's dielectric mixes diffuse and specular as `base·(1 − w) + w·specular`, where the
  run's model adds them (`albedo/π + w·GGX`);
- `metallicRoughnessTexture` (linear RGBA PNG): G = roughness = √α (the texel's effective
  α), B = metallic = 0, and in A the specular weight w clamped to [0, 1];
- `KHR_materials_specular`: `specularTexture` = the same image (the extension reads A) and
  `specularColorFactor` = 1 / 0.04 so that F0 = 1 at the default IOR 1.5: with F0 = 1
  Schlick's Fresnel is 1 at every angle, so the specular lobe is exactly `w · GGX(α)`, the
  run's Fresnel-free lobe.

Where the two models differ: the run's basis mixture of α values becomes one effective α per
texel (`Materials.alpha`); glTF's height-correlated Smith term replaces the run's separable
one; weights above 1 and albedos whose `albedo / (1 − w)` exceeds 1 are clamped (counted in
`asset.extras`). A viewer without KHR_materials_specular shows the default dielectric
(F0 = 0.04 with Fresnel) instead of the recovered specular weight, and the diffuse colour
brightened by 1 / (1 − w).

Texels outside the atlas charts are filled from the nearest chart texel so that bilinear
filtering and mip maps do not bleed black into the surface.
"""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np

from relight.colour import linear_to_srgb
from relight.errors import UserError
from relight.files import atomic_output

# F0 = min(0.04 · factor, 1) = 1 at IOR 1.5 (KHR_materials_specular's dielectric_f0).
SPECULAR_COLOR_FACTOR = 25.0


def _srgb8(linear: np.ndarray) -> np.ndarray:
    return np.round(linear_to_srgb(linear) * 255).astype(np.uint8)


def _fill_outside(image: np.ndarray, inside: np.ndarray) -> np.ndarray:
    """`image [R, R, C]` with every texel outside `inside [R, R]` set to its nearest inside texel."""
    from scipy import ndimage

    if inside.all() or not inside.any():
        return image
    _, (rows, cols) = ndimage.distance_transform_edt(~inside, return_indices=True)
    return image[rows, cols]


def _png(image: np.ndarray) -> bytes:
    """PNG bytes of an 8-bit `[R, R, 3|4]` image given in RGB(A) order."""
    import cv2

    bgr = image[..., [2, 1, 0, 3]] if image.shape[-1] == 4 else image[..., ::-1]
    ok, data = cv2.imencode(".png", np.ascontiguousarray(bgr))
    if not ok:
        raise ValueError("PNG encoding failed")
    return data.tobytes()


def material_images(mesh, materials) -> tuple[np.ndarray, np.ndarray, dict]:
    """The two textures (uint8 `[R, R, 3]` base colour in sRGB, uint8 `[R, R, 4]` linear
    occlusion-roughness-metallic-specular) and counts of clamped texels."""
    inside = mesh.texel_coverage()
    specular = materials.specular.astype(np.float64)
    weight = np.clip(specular, 0.0, 1.0)
    base = materials.albedo.astype(np.float64) / np.maximum(1.0 - weight, 1e-6)[..., None]
    clamped = {
        "specular_weight_above_1": int((specular[inside] > 1.0).sum()),
        "base_color_above_1": int((base[inside] > 1.0).any(-1).sum()),
    }
    rough = np.sqrt(materials.alpha.astype(np.float64))
    orm = np.stack([np.ones_like(rough), rough, np.zeros_like(rough), weight], -1)
    base8 = _srgb8(_fill_outside(base, inside))
    orm8 = np.round(np.clip(_fill_outside(orm, inside), 0.0, 1.0) * 255).astype(np.uint8)
    return base8, orm8, clamped


def glb_document(mesh, materials) -> tuple[dict, bytes]:
    """The glTF JSON document and its binary buffer for an `AtlasMesh` and its `Materials`."""
    if len(mesh.faces) == 0:
        raise ValueError("mesh.glb: the mesh has no faces")
    positions = np.ascontiguousarray(mesh.vertices, np.float32)
    normals = mesh.normals / np.maximum(np.linalg.norm(mesh.normals, axis=-1, keepdims=True), 1e-12)
    arrays = [
        positions,
        np.ascontiguousarray(normals, np.float32),
        np.ascontiguousarray(mesh.uv, np.float32),
        np.ascontiguousarray(mesh.faces.reshape(-1), np.uint32),
    ]
    base8, orm8, clamped = material_images(mesh, materials)
    images = [_png(base8), _png(orm8)]
    chunks, views, offset = [], [], 0
    for k, blob in enumerate([a.tobytes() for a in arrays] + images):
        pad = (-offset) % 4
        chunks.append(b"\0" * pad)
        offset += pad
        view = {"buffer": 0, "byteOffset": offset, "byteLength": len(blob)}
        if k < 3:
            view["target"] = 34962  # ARRAY_BUFFER
        elif k == 3:
            view["target"] = 34963  # ELEMENT_ARRAY_BUFFER
        views.append(view)
        chunks.append(blob)
        offset += len(blob)
    binary = b"".join(chunks)
    binary += b"\0" * ((-len(binary)) % 4)
    count = len(positions)
    accessors = [
        {"bufferView": 0, "componentType": 5126, "count": count, "type": "VEC3",
         "min": positions.min(0).tolist(), "max": positions.max(0).tolist()},
        {"bufferView": 1, "componentType": 5126, "count": count, "type": "VEC3"},
        {"bufferView": 2, "componentType": 5126, "count": count, "type": "VEC2"},
        {"bufferView": 3, "componentType": 5125, "count": int(arrays[3].size), "type": "SCALAR"},
    ]
    document = {
        "asset": {"version": "2.0", "generator": "relight",
                  "extras": {"clamped_texels": clamped, "texture_resolution": int(materials.resolution)}},
        "extensionsUsed": ["KHR_materials_specular"],
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": [{"mesh": 0, "name": "object"}],
        "meshes": [{"name": "object", "primitives": [{
            "attributes": {"POSITION": 0, "NORMAL": 1, "TEXCOORD_0": 2}, "indices": 3, "material": 0, "mode": 4}]}],
        "materials": [{
            "name": "recovered",
            "pbrMetallicRoughness": {
                "baseColorTexture": {"index": 0},
                "metallicRoughnessTexture": {"index": 1},
                "metallicFactor": 1.0,
                "roughnessFactor": 1.0,
            },
            "extensions": {"KHR_materials_specular": {
                "specularFactor": 1.0,
                "specularTexture": {"index": 1},
                "specularColorFactor": [SPECULAR_COLOR_FACTOR] * 3,
            }},
        }],
        "samplers": [{"magFilter": 9729, "minFilter": 9987, "wrapS": 33071, "wrapT": 33071}],
        "images": [{"bufferView": 4, "mimeType": "image/png", "name": "base_color"},
                   {"bufferView": 5, "mimeType": "image/png", "name": "roughness_metallic_specular"}],
        "textures": [{"sampler": 0, "source": 0}, {"sampler": 0, "source": 1}],
        "accessors": accessors,
        "bufferViews": views,
        "buffers": [{"byteLength": len(binary)}],
    }
    return document, binary


def write_glb(path: str | Path, mesh, materials) -> dict:
    """Write `path` (a .glb, atomically) from an `AtlasMesh` and its `Materials`; returns
    the counts of clamped texels."""
    if materials.resolution != mesh.resolution:
        raise ValueError(f"materials are {materials.resolution}², the atlas is {mesh.resolution}²")
    document, binary = glb_document(mesh, materials)
    text = json.dumps(document, separators=(",", ":"), allow_nan=False).encode()
    text += b" " * ((-len(text)) % 4)
    total = 12 + 8 + len(text) + 8 + len(binary)
    data = (struct.pack("<4sII", b"glTF", 2, total) + struct.pack("<I4s", len(text), b"JSON") + text
            + struct.pack("<I4s", len(binary), b"BIN\0") + binary)
    path = Path(path)
    try:
        with atomic_output(path) as tmp:
            Path(tmp).write_bytes(data)
    except OSError as e:
        raise UserError(f"{path}: could not write ({e.strerror or e})") from None
    return document["asset"]["extras"]["clamped_texels"]


def read_glb(path: str | Path) -> tuple[dict, bytes]:
    """The JSON document and binary chunk of a .glb (for tests and tools)."""
    data = Path(path).read_bytes()
    magic, version, total = struct.unpack_from("<4sII", data, 0)
    if magic != b"glTF" or version != 2 or total != len(data):
        raise UserError(f"{path}: not a glTF 2.0 binary")
    length, kind = struct.unpack_from("<I4s", data, 12)
    document = json.loads(data[20:20 + length])
    blength, bkind = struct.unpack_from("<I4s", data, 20 + length)
    if kind != b"JSON" or bkind != b"BIN\0":
        raise UserError(f"{path}: malformed glTF chunks")
    return document, data[28 + length:28 + length + blength]
