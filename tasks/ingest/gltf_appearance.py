"""The surface look of a glTF mesh (UVs, materials, textures, images), for carrying it into exports.

Kept apart from the geometry reader: fitting never needs it. Vertex and face order are exactly the
geometry reader's (scene nodes depth-first, each mesh's primitives in order, every POSITION).
Only what references ``TEXCOORD_0`` is kept; material extensions and textures without a plain
image source are dropped (their factors stay), so a copy needs no extension support.
"""

from __future__ import annotations

import mimetypes
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ...data_schemas.errors import InputError
from .gltf import GltfDocument, _mesh_of, _primitives, _scene_order, _triangles, load_gltf_document, read_accessor
from .gltf_document import get_dict, get_int, get_str
from .resources import decode_data_uri, read_regular_file, resolve_reference

# Images larger than this are refused (a texture is a few MiB; the guard keeps a bogus one out of memory).
MAX_IMAGE_BYTES = 256 << 20

TEXTURE_SLOTS = (
    ("pbrMetallicRoughness", "baseColorTexture"),
    ("pbrMetallicRoughness", "metallicRoughnessTexture"),
    (None, "normalTexture"),
    (None, "occlusionTexture"),
    (None, "emissiveTexture"),
)


@dataclass
class Appearance:
    """UVs and materials of a mesh.

    Attributes
    ----------
    texcoords : (N, 2) float32 TEXCOORD_0, zeros where a primitive has none; None if none has
    face_materials : (F,) int64 index into ``materials`` per triangle, -1 for none
    materials, textures, samplers : glTF JSON objects, re-indexed among themselves
    images : (bytes, mimeType) per image
    """

    texcoords: np.ndarray | None
    face_materials: np.ndarray
    materials: list[dict]
    textures: list[dict]
    samplers: list[dict]
    images: list[tuple[bytes, str]]


def _image_bytes(doc: GltfDocument, index: int) -> tuple[bytes, str] | None:
    """An image's bytes and media type; None for an external image that is not there.

    External images are read confined to the model's folder (regular files, at most
    ``MAX_IMAGE_BYTES``); one that leads elsewhere is an :class:`InputError`.
    """
    image, where = doc.item("images", index), f"images[{index}]"
    mime = get_str(doc, image, "mimeType", where, "")
    view_index = get_int(doc, image, "bufferView", where, None)
    if view_index is not None:
        view = doc.item("bufferViews", view_index)
        buffer = get_int(doc, view, "buffer", f"bufferViews[{view_index}]")
        if buffer >= len(doc.buffers):
            raise doc.fail(f"bufferViews[{view_index}] refers to missing buffer {buffer}")
        start = get_int(doc, view, "byteOffset", f"bufferViews[{view_index}]", 0)
        data = doc.buffers[buffer][start : start + get_int(doc, view, "byteLength", f"bufferViews[{view_index}]")]
        return data, mime or "image/png"
    uri = get_str(doc, image, "uri", where, None)
    if uri is None:
        return None
    if uri.startswith("data:"):
        data, uri_mime = decode_data_uri(doc.path, uri, None, where)
        return data, uri_mime or "image/png"
    target = resolve_reference(doc.path, uri, where, missing_ok=True)
    if target is None:
        return None
    data = read_regular_file(target, MAX_IMAGE_BYTES, f"{where} file {uri!r}")
    return data, mime or mimetypes.guess_type(target.name)[0] or "image/png"


def _copy_materials(
    doc: GltfDocument, used: list[int]
) -> tuple[list[dict], list[dict], list[dict], list[tuple[bytes, str]]]:
    """The used materials with their TEXCOORD_0 textures, images and samplers, re-indexed."""
    textures, samplers, images = [], [], []
    texture_of: dict[int, int | None] = {}
    image_of: dict[int, int | None] = {}
    sampler_of: dict[int, int] = {}

    def texture(index: int) -> int | None:
        if index not in texture_of:
            source = doc.item("textures", index).get("source")
            texture_of[index] = None
            if isinstance(source, int):
                if source not in image_of:
                    found = _image_bytes(doc, source)
                    image_of[source] = None if found is None else len(images)
                    if found is not None:
                        images.append(found)
                if image_of[source] is not None:
                    entry: dict = {"source": image_of[source]}
                    sampler = doc.item("textures", index).get("sampler")
                    if isinstance(sampler, int):
                        if sampler not in sampler_of:
                            sampler_of[sampler] = len(samplers)
                            samplers.append(
                                {
                                    k: v
                                    for k, v in doc.item("samplers", sampler).items()
                                    if k in ("magFilter", "minFilter", "wrapS", "wrapT")
                                }
                            )
                        entry["sampler"] = sampler_of[sampler]
                    texture_of[index] = len(textures)
                    textures.append(entry)
        return texture_of[index]

    materials = []
    for index in used:
        source = doc.item("materials", index)
        material = {k: v for k, v in source.items() if k not in ("extensions", "extras")}
        if isinstance(material.get("pbrMetallicRoughness"), dict):
            material["pbrMetallicRoughness"] = {
                k: v for k, v in material["pbrMetallicRoughness"].items() if k not in ("extensions", "extras")
            }
        for parent, slot in TEXTURE_SLOTS:
            holder = material.get(parent, {}) if parent else material
            ref = holder.get(slot) if isinstance(holder, dict) else None
            if not isinstance(ref, dict):
                if isinstance(holder, dict):
                    holder.pop(slot, None)
                continue
            new = texture(ref["index"]) if ref.get("texCoord", 0) == 0 and isinstance(ref.get("index"), int) else None
            if new is None:
                del holder[slot]
            else:
                holder[slot] = {**{k: v for k, v in ref.items() if k not in ("extensions", "extras")}, "index": new}
        materials.append(material)
    return materials, textures, samplers, images


def read_appearance(path: str | os.PathLike[str]) -> Appearance:
    """UVs and materials of a glTF/GLB in the geometry reader's vertex and face order."""
    doc = load_gltf_document(path)
    order, _ = _scene_order(doc)
    uvs, face_materials, any_uv = [], [], False
    for node_index in order:
        mesh = _mesh_of(doc, node_index)
        if mesh is None:
            continue
        for prim in _primitives(doc, mesh, f"nodes[{node_index}]"):
            attrs = get_dict(doc, prim, "attributes", f"the mesh of nodes[{node_index}]", {})
            if "POSITION" not in attrs:
                continue
            n = get_int(doc, doc.item("accessors", attrs["POSITION"]), "count", f"accessors[{attrs['POSITION']}]")
            if "TEXCOORD_0" in attrs:
                uv = read_accessor(doc, attrs["TEXCOORD_0"]).astype(np.float32)
                if uv.shape != (n, 2):
                    raise InputError(doc.path, f"TEXCOORD_0 has shape {uv.shape}, the primitive has {n} positions")
                any_uv = True
            else:
                uv = np.zeros((n, 2), np.float32)
            uvs.append(uv)
            material = prim.get("material")
            face_materials.append(
                np.full(len(_triangles(doc, prim, n)), material if isinstance(material, int) else -1, dtype=np.int64)
            )
    face_material = np.concatenate(face_materials) if face_materials else np.zeros(0, np.int64)
    used = sorted(int(m) for m in np.unique(face_material) if m >= 0)
    materials, textures, samplers, images = _copy_materials(doc, used)
    return Appearance(
        texcoords=np.concatenate(uvs) if any_uv else None,
        face_materials=np.where(face_material >= 0, np.searchsorted(np.array(used, dtype=np.int64), face_material), -1),
        materials=materials,
        textures=textures,
        samplers=samplers,
        images=images,
    )


def has_appearance(path: str | os.PathLike[str]) -> bool:
    """Whether ``path`` is a glTF file (the only format whose look is carried into exports)."""
    return Path(path).suffix.lower() in (".glb", ".gltf")
