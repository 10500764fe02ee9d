"""``material.gltf``: the extracted material as a glTF 2.0 asset a texture artist can drop into
Blender, Substance or a web viewer (docs/DESIGN.md section 3).

One textured quad (4 vertices, 2 triangles; POSITION, NORMAL, TEXCOORD_0, indices) in the XY
plane facing +Z, centred on the origin, its size in metres (the sample's physical size when the
capture knows it, else the material's aspect at a longer side of 1 m), and one material:
``pbrMetallicRoughness`` with ``baseColorTexture`` -> the texture PNG (a relative URI, so the
asset travels with its run folder), ``metallicFactor`` 0 and ``roughnessFactor`` given (1 = fully
rough, what a diffuse texture is without an estimate). The binary buffer is embedded as a
base64 ``data:`` URI, so the asset is one JSON file plus its texture. Plain ``json`` and
``struct``: the bytes depend only on the arguments.
"""

from __future__ import annotations

import base64
import json
import math
import struct

# glTF constants
FLOAT, UNSIGNED_SHORT = 5126, 5123
ARRAY_BUFFER, ELEMENT_ARRAY_BUFFER = 34962, 34963
LINEAR, LINEAR_MIPMAP_LINEAR = 9729, 9987
CLAMP_TO_EDGE, REPEAT = 33071, 10497


def quad_size(physical_m=None, aspect: float = 1.0) -> tuple[float, float]:
    """(width, height) in metres: ``physical_m`` when it is two positive finite numbers, else
    ``aspect`` (width / height) with the longer side 1 m."""
    try:
        w, h = (float(v) for v in physical_m)
        if all(math.isfinite(v) and v > 0 for v in (w, h)):
            return w, h
    except (TypeError, ValueError):
        pass
    aspect = float(aspect) if math.isfinite(float(aspect)) and aspect > 0 else 1.0
    return (1.0, 1.0 / aspect) if aspect >= 1 else (aspect, 1.0)


def quad_gltf(
    texture_uri: str,
    size_m: tuple[float, float],
    *,
    roughness: float = 1.0,
    repeat: bool = False,
    name: str = "difftex material",
) -> dict:
    """The glTF document (a dict) of a ``size_m`` quad showing ``texture_uri``.

    UV (0, 0) is the texture's top-left corner (glTF's convention: v grows down the image),
    at the quad's top-left vertex (-w/2, +h/2, 0); triangles wind counter-clockwise seen from
    +Z, the normal. ``repeat``: REPEAT wrapping (a tileable texture) instead of CLAMP_TO_EDGE."""
    # float32 half-sizes, so the accessors' min/max equal the stored positions exactly
    w, h = (struct.unpack("<f", struct.pack("<f", float(v) / 2))[0] for v in size_m[:2])
    positions = [(-w, h, 0.0), (w, h, 0.0), (w, -h, 0.0), (-w, -h, 0.0)]
    normals = [(0.0, 0.0, 1.0)] * 4
    uvs = [(0.0, 0.0), (1.0, 0.0), (1.0, 1.0), (0.0, 1.0)]
    indices = [0, 3, 2, 0, 2, 1]
    blobs = [
        b"".join(struct.pack("<3f", *p) for p in positions),
        b"".join(struct.pack("<3f", *n) for n in normals),
        b"".join(struct.pack("<2f", *t) for t in uvs),
        struct.pack("<6H", *indices),
    ]
    views, offset = [], 0
    for blob, target in zip(blobs, (ARRAY_BUFFER,) * 3 + (ELEMENT_ARRAY_BUFFER,)):
        views.append({"buffer": 0, "byteOffset": offset, "byteLength": len(blob), "target": target})
        offset += len(blob)  # every blob is a multiple of 4 bytes: the views stay aligned
    data = b"".join(blobs)
    wrap = REPEAT if repeat else CLAMP_TO_EDGE
    return {
        "asset": {"version": "2.0", "generator": "difftex"},
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": [{"mesh": 0, "name": name}],
        "meshes": [
            {
                "name": name,
                "primitives": [
                    {
                        "attributes": {"POSITION": 0, "NORMAL": 1, "TEXCOORD_0": 2},
                        "indices": 3,
                        "material": 0,
                        "mode": 4,
                    }
                ],
            }
        ],
        "materials": [
            {
                "name": name,
                "doubleSided": True,
                "pbrMetallicRoughness": {
                    "baseColorTexture": {"index": 0, "texCoord": 0},
                    "metallicFactor": 0.0,
                    "roughnessFactor": float(min(max(roughness, 0.0), 1.0)),
                },
            }
        ],
        "textures": [{"source": 0, "sampler": 0}],
        "samplers": [
            {"magFilter": LINEAR, "minFilter": LINEAR_MIPMAP_LINEAR, "wrapS": wrap, "wrapT": wrap}
        ],
        "images": [{"uri": texture_uri}],
        "buffers": [
            {
                "byteLength": len(data),
                "uri": "data:application/octet-stream;base64,"
                + base64.b64encode(data).decode("ascii"),
            }
        ],
        "bufferViews": views,
        "accessors": [
            {
                "bufferView": 0,
                "componentType": FLOAT,
                "count": 4,
                "type": "VEC3",
                "min": [-w, -h, 0.0],
                "max": [w, h, 0.0],
            },
            {"bufferView": 1, "componentType": FLOAT, "count": 4, "type": "VEC3"},
            {"bufferView": 2, "componentType": FLOAT, "count": 4, "type": "VEC2"},
            {"bufferView": 3, "componentType": UNSIGNED_SHORT, "count": 6, "type": "SCALAR"},
        ],
    }


def encode_gltf(document: dict) -> bytes:
    """The document as the bytes of a ``.gltf`` file (UTF-8 JSON, stable key order)."""
    return json.dumps(document, indent=1).encode("utf-8") + b"\n"
