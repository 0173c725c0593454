"""glTF 2.0 documents: the container (``.glb`` / ``.gltf``), confined buffers, typed JSON and accessors.

Every value read from the JSON goes through a typed getter (:func:`get_int`, :func:`get_list` ...) so
that a wrong type (``asset: null``, a string where a node index belongs, a node that is not an object)
is an :class:`InputError` naming the file, the element and what was expected, never a Python error.
External buffers and images are read through :mod:`.resources` (inside the model's folder, regular
files, no further than ``byteLength``).
"""

from __future__ import annotations

import json
import os
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ...data_schemas.errors import InputError
from .base import MAX_ABS_VALUE, guard_allocation
from .resources import decode_data_uri, read_referenced_file, read_regular_file, resolve_reference

GLB_MAGIC = b"glTF"
CHUNK_JSON = 0x4E4F534A
CHUNK_BIN = 0x004E4942
COMPONENT_DTYPES = {
    5120: np.dtype("<i1"),
    5121: np.dtype("<u1"),
    5122: np.dtype("<i2"),
    5123: np.dtype("<u2"),
    5125: np.dtype("<u4"),
    5126: np.dtype("<f4"),
}
TYPE_COMPONENTS = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}
# Normalised integers map to [0, 1] or [-1, 1] (glTF 2.0, "Animations" and "Meshes" sections).
NORMALIZED_SCALE = {5120: 127.0, 5121: 255.0, 5122: 32767.0, 5123: 65535.0, 5125: 4294967295.0}
# Required extensions that change nothing the reader evaluates (materials, textures, lights), or
# that it handles (quantized attributes); any other required extension is refused by name.
HARMLESS_EXTENSIONS = (
    "KHR_materials_",
    "KHR_texture_",
    "EXT_texture_webp",
    "KHR_lights_punctual",
    "KHR_mesh_quantization",
)
# JSON deeper than this is refused before Python's parser recurses (glTF needs fewer than 10 levels).
MAX_JSON_DEPTH = 64
_REQUIRED = object()


@dataclass
class GltfDocument:
    """The parsed JSON and the bytes of each buffer.

    Attributes
    ----------
    path : the ``.glb`` / ``.gltf`` file
    json : the top-level JSON object
    buffers : bytes of each buffer (exactly ``byteLength`` long, or the GLB chunk)
    decoded : accessors decoded so far (read-only arrays, see :func:`read_accessor`)
    """

    path: Path
    json: dict
    buffers: list[bytes]
    decoded: dict[int, np.ndarray] = field(default_factory=dict)  # accessor -> read-only decoded values

    def fail(self, problem: str) -> InputError:
        """An :class:`InputError` naming this file."""
        return InputError(self.path, problem)

    def items(self, key: str) -> list:
        """The top-level array ``key`` (empty when absent)."""
        value = self.json.get(key, [])
        if not isinstance(value, list):
            raise self.fail(f"'{key}' must be a list, got {_type_name(value)}")
        return value

    def item(self, key: str, index: object) -> dict:
        """Element ``index`` of the top-level array ``key``, checked to exist and be an object."""
        items = self.items(key)
        if not _is_int(index) or not 0 <= index < len(items):
            raise self.fail(f"{key}[{_show(index)}] does not exist ({len(items)} {key})")
        value = items[index]
        if not isinstance(value, dict):
            raise self.fail(f"{key}[{index}] must be an object, got {_type_name(value)}")
        return value


def _is_int(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _type_name(value: object) -> str:
    names = {dict: "an object", list: "a list", str: "a string", bool: "true/false", int: "a number", float: "a number"}
    return "null" if value is None else names.get(type(value), type(value).__name__)


def _show(value: object) -> str:
    text = json.dumps(value) if isinstance(value, (int, float, str, bool, type(None))) else _type_name(value)
    return text if len(text) <= 40 else text[:37] + "..."


def _field(where: str, key: str) -> str:
    """How messages name field ``key`` of ``where`` (``''`` is the top-level object)."""
    return f"{where}.{key}" if where else f"'{key}'"


def get_value(doc: GltfDocument, obj: dict, key: str, where: str, default: Any = _REQUIRED) -> Any:
    """``obj[key]``, or ``default`` when absent; a missing required key is an :class:`InputError`."""
    if key in obj:
        return obj[key]
    if default is _REQUIRED:
        raise doc.fail(f"{where or 'the document'} has no '{key}'")
    return default


def get_int(doc: GltfDocument, obj: dict, key: str, where: str, default: Any = _REQUIRED, minimum: int = 0) -> Any:
    """An integer field (``default`` when absent, which may be None), at least ``minimum``."""
    value = get_value(doc, obj, key, where, default)
    if value is default and key not in obj:
        return value
    if not _is_int(value) or value < minimum:
        raise doc.fail(f"{_field(where, key)} must be an integer >= {minimum}, got {_show(value)}")
    return value


def get_str(doc: GltfDocument, obj: dict, key: str, where: str, default: Any = _REQUIRED) -> Any:
    """A string field (``default`` when absent)."""
    value = get_value(doc, obj, key, where, default)
    if key in obj and not isinstance(value, str):
        raise doc.fail(f"{_field(where, key)} must be a string, got {_show(value)}")
    return value


def get_list(doc: GltfDocument, obj: dict, key: str, where: str, default: Any = _REQUIRED) -> Any:
    """A list field (``default`` when absent)."""
    value = get_value(doc, obj, key, where, default)
    if key in obj and not isinstance(value, list):
        raise doc.fail(f"{_field(where, key)} must be a list, got {_type_name(value)}")
    return value


def get_dict(doc: GltfDocument, obj: dict, key: str, where: str, default: Any = _REQUIRED) -> Any:
    """An object field (``default`` when absent)."""
    value = get_value(doc, obj, key, where, default)
    if key in obj and not isinstance(value, dict):
        raise doc.fail(f"{_field(where, key)} must be an object, got {_type_name(value)}")
    return value


def get_indices(doc: GltfDocument, obj: dict, key: str, where: str) -> list[int]:
    """A list of non-negative integers (empty when absent)."""
    values = get_list(doc, obj, key, where, [])
    if not all(_is_int(v) and v >= 0 for v in values):
        raise doc.fail(f"{_field(where, key)} must list non-negative integers")
    return values


def get_numbers(
    doc: GltfDocument, obj: dict, key: str, where: str, default: list[float], size: int | None
) -> np.ndarray:
    """A list of finite numbers of length ``size`` (any length when None), as float64."""
    values = get_list(doc, obj, key, where, default)
    if size is not None and len(values) != size:
        raise doc.fail(f"{_field(where, key)} must hold {size} numbers, got {len(values)}")
    if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values):
        raise doc.fail(f"{_field(where, key)} must hold numbers only")
    array = np.asarray(values, dtype=np.float64)
    if not (np.abs(array) <= MAX_ABS_VALUE).all():
        raise doc.fail(f"{_field(where, key)} holds a non-finite or absurd number")
    return array


def _json_depth_ok(text: bytes) -> bool:
    """Whether brackets outside strings nest at most ``MAX_JSON_DEPTH`` deep (vectorised scan)."""
    raw = np.frombuffer(text, dtype=np.uint8)
    quote = raw == ord('"')
    escaped = np.zeros_like(quote)
    backslash = np.flatnonzero(raw == ord("\\"))
    if backslash.size:
        # a quote is escaped when an odd run of backslashes precedes it
        run_start = np.r_[True, np.diff(backslash) != 1]
        run_len = np.bincount(np.cumsum(run_start) - 1)
        after = backslash[np.flatnonzero(np.r_[run_start[1:], True])] + 1  # the byte after each run
        hit = (run_len % 2 == 1) & (after < raw.size)
        escaped[after[hit]] = True
    real_quote = quote & ~escaped
    inside = (np.cumsum(real_quote) % 2 == 1) & ~real_quote
    step = np.where(~inside & ((raw == ord("[")) | (raw == ord("{"))), 1, 0) - np.where(
        ~inside & ((raw == ord("]")) | (raw == ord("}"))), 1, 0
    )
    return raw.size == 0 or int(np.cumsum(step).max(initial=0)) <= MAX_JSON_DEPTH


def _parse_json(path: Path, text: bytes, what: str) -> Any:
    if not _json_depth_ok(text):
        raise InputError(path, f"{what} nests deeper than {MAX_JSON_DEPTH} levels (not a glTF document)")
    try:
        return json.loads(text.decode("utf-8"), parse_constant=_refuse_constant)
    except UnicodeDecodeError as exc:
        raise InputError(path, f"{what} is not UTF-8 text (byte {exc.start})") from exc
    except json.JSONDecodeError as exc:
        raise InputError(
            path, f"{what} is not valid JSON ({exc.msg} at line {exc.lineno}, column {exc.colno})"
        ) from exc
    except RecursionError as exc:
        raise InputError(path, f"{what} nests too deeply to read (not a glTF document)") from exc
    except ValueError as exc:  # _refuse_constant's words: NaN, Infinity and -Infinity are not JSON numbers
        raise InputError(path, f"{what} is not valid JSON ({exc})") from exc


def _refuse_constant(name: str) -> float:
    raise ValueError(f"{name} is not a JSON number")


def load_gltf_document(path: str | os.PathLike[str]) -> GltfDocument:
    """Parse a ``.glb`` or ``.gltf`` file and load its buffers.

    Raises
    ------
    InputError
        For anything that is not a readable glTF 2.0 document, and for buffers that lead outside the
        file's folder, are not regular files or hold fewer bytes than declared.
    """
    doc, glb_bin = _load_json(Path(path))
    doc.buffers = [_load_buffer(doc, i, glb_bin) for i in range(len(doc.items("buffers")))]
    return doc


def external_references(path: str | os.PathLike[str]) -> list[Path]:
    """The files a glTF reads besides itself (external buffers and images), resolved inside its folder.

    For cache keys: a ``.gltf`` whose ``.bin`` changes is a changed input. Images that are not there
    are left out (the reader drops them too); anything leading outside the folder is an InputError.
    """
    doc, _ = _load_json(Path(path))
    out = []
    for key in ("buffers", "images"):
        for i in range(len(doc.items(key))):
            uri = get_str(doc, doc.item(key, i), "uri", f"{key}[{i}]", None)
            if uri is not None and not uri.startswith("data:"):
                target = resolve_reference(doc.path, uri, f"{key}[{i}]", missing_ok=key == "images")
                if target is not None and target not in out:
                    out.append(target)
    return out


def _load_json(path: Path) -> tuple[GltfDocument, bytes | None]:
    """The document's JSON (checked to be glTF 2.x, buffers not loaded) and the GLB binary chunk."""
    data = read_regular_file(path)
    if not data:
        raise InputError(path, "empty file")
    glb_bin: bytes | None = None
    if data[:4] == GLB_MAGIC:
        doc_json, glb_bin = _parse_glb(path, data)
    else:
        if data.lstrip()[:1] != b"{":
            raise InputError(path, "not glTF: no 'glTF' magic and not a JSON object")
        doc_json = _parse_json(path, data, "glTF JSON")
    if not isinstance(doc_json, dict):
        raise InputError(path, f"not glTF: the JSON is {_type_name(doc_json)}, not an object")
    asset = doc_json.get("asset")
    if not isinstance(asset, dict):
        raise InputError(path, f"not glTF: 'asset' must be an object, got {_type_name(asset)}")
    version = asset.get("version")
    if not isinstance(version, str) or not version.startswith("2."):
        raise InputError(path, f'unsupported glTF version {_show(version)} (need "2.x")')
    doc = GltfDocument(path, doc_json, [])
    required = get_list(doc, doc_json, "extensionsRequired", "", [])
    unsupported = [e for e in required if not (isinstance(e, str) and e.startswith(HARMLESS_EXTENSIONS))]
    if unsupported:
        # geometry we cannot decode (Draco, meshopt) would otherwise be read as zeros without a word
        names = ", ".join(str(e) for e in unsupported)
        raise InputError(path, f"needs glTF extensions this reader does not support: {names}")
    return doc, glb_bin


def _parse_glb(path: Path, data: bytes) -> tuple[Any, bytes | None]:
    if len(data) < 20:
        raise InputError(path, f"truncated GLB header ({len(data)} bytes)")
    _, version, length = struct.unpack_from("<4sII", data, 0)
    if version != 2:
        raise InputError(path, f"unsupported GLB container version {version}")
    if length > len(data):
        raise InputError(path, f"truncated GLB: header says {length} bytes, file has {len(data)}")
    offset, doc_json, bin_chunk = 12, None, None
    while offset + 8 <= length:
        chunk_len, chunk_type = struct.unpack_from("<II", data, offset)
        start, end = offset + 8, offset + 8 + chunk_len
        if end > length:
            raise InputError(path, f"truncated GLB chunk at byte {offset}: {chunk_len} bytes past the end")
        if chunk_type == CHUNK_JSON and doc_json is None:
            doc_json = _parse_json(path, data[start:end], "GLB JSON chunk")
        elif chunk_type == CHUNK_BIN and bin_chunk is None:
            bin_chunk = data[start:end]
        offset = end + (-chunk_len % 4)
    if doc_json is None:
        raise InputError(path, "GLB has no JSON chunk")
    return doc_json, bin_chunk


def _load_buffer(doc: GltfDocument, index: int, glb_bin: bytes | None) -> bytes:
    buf = doc.item("buffers", index)
    where = f"buffers[{index}]"
    length = get_int(doc, buf, "byteLength", where)
    uri = get_str(doc, buf, "uri", where, None)
    if uri is None:
        if glb_bin is None:
            raise doc.fail(f"{where} has no uri and the file has no GLB binary chunk")
        if len(glb_bin) < length:
            raise doc.fail(f"{where} holds {len(glb_bin)} bytes, byteLength says {length}")
        return glb_bin
    if uri.startswith("data:"):
        guard_allocation(str(doc.path), length, 1, f"{where} byte")
        return decode_data_uri(doc.path, uri, length, where)[0]
    return read_referenced_file(doc.path, uri, length, where)


def read_accessor(doc: GltfDocument, index: object) -> np.ndarray:
    """Decode an accessor to a ``(count, components)`` array (float64 when normalised or float).

    Handles byte strides, accessors without a buffer view (zeros), sparse substitution and
    normalised integers. Every range is checked before any view is made; float values must be
    finite and within ``MAX_ABS_VALUE``. Each accessor is decoded once per document (samplers share
    key times); the array returned is read-only.
    """
    if isinstance(index, int) and index in doc.decoded:
        return doc.decoded[index]
    values = _decode_accessor(doc, index)
    values.flags.writeable = False
    doc.decoded[index] = values
    return values


def _decode_accessor(doc: GltfDocument, index: object) -> np.ndarray:
    acc = doc.item("accessors", index)
    where = f"accessors[{index}]"
    component = get_int(doc, acc, "componentType", where)
    kind = get_str(doc, acc, "type", where)
    if component not in COMPONENT_DTYPES:
        raise doc.fail(f"{where}.componentType {component} is not a glTF component type")
    if kind not in TYPE_COMPONENTS:
        raise doc.fail(f"{where}.type {kind!r} is not a glTF accessor type")
    dtype, width = COMPONENT_DTYPES[component], TYPE_COMPONENTS[kind]
    count = get_int(doc, acc, "count", where)
    guard_allocation(str(doc.path), count, width * 8, f"{where} element")
    view = get_int(doc, acc, "bufferView", where, None)
    if view is not None:
        offset = get_int(doc, acc, "byteOffset", where, 0)
        values = _strided_view(doc, view, offset, dtype, width, count, where)
    else:
        values = np.zeros((count, width), dtype=dtype)
    sparse = get_dict(doc, acc, "sparse", where, None)
    if sparse is not None:
        values = _apply_sparse(doc, sparse, values, f"{where}.sparse")
    if dtype.kind == "f":
        out = values.astype(np.float64)
        if out.size and not (np.abs(out) <= MAX_ABS_VALUE).all():
            raise doc.fail(f"{where} holds non-finite or absurd numbers (NaN, infinity or beyond {MAX_ABS_VALUE:g})")
        return out
    if acc.get("normalized") is True and component in NORMALIZED_SCALE:
        return np.maximum(values.astype(np.float64) / NORMALIZED_SCALE[component], -1.0)
    return np.array(values)


def _apply_sparse(doc: GltfDocument, sparse: dict, values: np.ndarray, where: str) -> np.ndarray:
    values = values.copy()
    n = get_int(doc, sparse, "count", where)
    indices_obj = get_dict(doc, sparse, "indices", where)
    values_obj = get_dict(doc, sparse, "values", where)
    idx_component = get_int(doc, indices_obj, "componentType", f"{where}.indices")
    if idx_component not in (5121, 5123, 5125):
        raise doc.fail(f"{where}.indices.componentType {idx_component} is not an unsigned integer type")
    indices = _strided_view(
        doc,
        get_int(doc, indices_obj, "bufferView", f"{where}.indices"),
        get_int(doc, indices_obj, "byteOffset", f"{where}.indices", 0),
        COMPONENT_DTYPES[idx_component],
        1,
        n,
        f"{where}.indices",
        tight=True,
    )[:, 0]
    subst = _strided_view(
        doc,
        get_int(doc, values_obj, "bufferView", f"{where}.values"),
        get_int(doc, values_obj, "byteOffset", f"{where}.values", 0),
        values.dtype,
        values.shape[1],
        n,
        f"{where}.values",
        tight=True,
    )
    if n and int(indices.max()) >= values.shape[0]:
        raise doc.fail(f"{where} index {int(indices.max())} >= count {values.shape[0]}")
    values[indices.astype(np.int64)] = subst
    return values


def _strided_view(
    doc: GltfDocument,
    view_index: int,
    offset: int,
    dtype: np.dtype,
    width: int,
    count: int,
    what: str,
    tight: bool = False,
) -> np.ndarray:
    """A (count, width) view into a buffer view, every byte it touches checked to lie inside it."""
    view = doc.item("bufferViews", view_index)
    where = f"bufferViews[{view_index}]"
    buffer_index = get_int(doc, view, "buffer", where)
    if buffer_index >= len(doc.buffers):
        raise doc.fail(f"{where} refers to missing buffer {buffer_index} ({len(doc.buffers)} buffers)")
    buffer = doc.buffers[buffer_index]
    element = dtype.itemsize * width
    stride = element if tight else get_int(doc, view, "byteStride", where, 0) or element
    if stride < element:
        raise doc.fail(f"{where}.byteStride {stride} is smaller than the {element}-byte elements of {what}")
    view_offset = get_int(doc, view, "byteOffset", where, 0)
    view_end = view_offset + get_int(doc, view, "byteLength", where)
    start = view_offset + offset
    need = start + (stride * (count - 1) + element if count else 0)
    if need > view_end or view_end > len(buffer):
        raise doc.fail(f"{what} reads bytes up to {need}, past {where} (ends at {min(view_end, len(buffer))})")
    if count == 0:
        return np.zeros((0, width), dtype=dtype)
    return np.ndarray((count, width), dtype=dtype, buffer=buffer, offset=start, strides=(stride, dtype.itemsize))


def check_key_times(doc: GltfDocument, key_times: np.ndarray, where: str) -> None:
    """Refuse (K,) key times that are empty or decreasing (non-finite ones are refused when decoded)."""
    if key_times.size == 0 or np.any(np.diff(key_times) < 0):
        raise doc.fail(f"{where} has no key times or decreasing ones")
