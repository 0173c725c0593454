"""Binary FBX node tree: the record parser (FBX 7.x, 32- and 64-bit record headers).

Every offset, count and compressed size is checked against the file before it is used; arrays are
size-guarded before they are inflated. Damage of any kind is an :class:`InputError`.
"""

from __future__ import annotations

import os
import struct
import zlib
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ...data_schemas.errors import InputError
from .base import guard_allocation
from .resources import read_regular_file

# FBX time unit: ticks per second (FbxTime, FBX 7.x).
KTIME_PER_SECOND = 46186158000

BINARY_MAGIC = b"Kaydara FBX Binary  \x00\x1a\x00"
MAX_NODE_DEPTH = 64

# Array property type code -> (numpy dtype, bytes per item).
_ARRAY_TYPES: dict[str, tuple[str, int]] = {
    "f": ("<f4", 4),
    "d": ("<f8", 8),
    "l": ("<i8", 8),
    "i": ("<i4", 4),
    "b": ("u1", 1),
}
# Scalar property type code -> struct format.
_SCALAR_TYPES: dict[str, str] = {"Y": "<h", "C": "?", "I": "<i", "F": "<f", "D": "<d", "L": "<q"}


# --------------------------------------------------------------------------------------------
# Binary node tree
# --------------------------------------------------------------------------------------------


@dataclass
class FbxNode:
    """One record of the FBX node tree: a name, its property values and its children."""

    name: str
    props: list[Any]
    children: list[FbxNode] = field(default_factory=list)

    def find(self, name: str) -> FbxNode | None:
        """First child called ``name``, or None."""
        for child in self.children:
            if child.name == name:
                return child
        return None

    def find_all(self, name: str) -> list[FbxNode]:
        """Every direct child named ``name``, in file order."""
        return [child for child in self.children if child.name == name]

    def value(self, name: str, default: Any = None) -> Any:
        """First property of the first child called ``name`` (``default`` when absent)."""
        child = self.find(name)
        if child is None or not child.props:
            return default
        return child.props[0]


class _BinaryReader:
    """Recursive-descent parser over the whole file's bytes, raising InputError on any damage."""

    def __init__(self, data: bytes, source: str):
        self.data = data
        self.source = source
        self.size = len(data)

    def fail(self, problem: str) -> InputError:
        return InputError(self.source, problem)

    def parse(self) -> tuple[int, list[FbxNode]]:
        data = self.data
        if len(data) < 27 or not data.startswith(BINARY_MAGIC):
            raise self.fail("not a binary FBX file (bad magic)")
        version = struct.unpack_from("<I", data, 23)[0]
        if not 7000 <= version < 8000:
            raise self.fail(f"unsupported FBX version {version} (only 7.x binary files are read)")
        # 7500 widened the record header's offsets and counts from 32 to 64 bits.
        self.header = struct.Struct("<QQQB" if version >= 7500 else "<IIIB")
        nodes: list[FbxNode] = []
        offset = 27
        while True:
            if offset + self.header.size > self.size:
                raise self.fail(f"truncated file: ends at byte {self.size} without the end-of-records marker")
            node, offset = self._node(offset, 0)
            if node is None:
                break
            nodes.append(node)
        if not nodes:
            raise self.fail("empty FBX file: no top-level records")
        return version, nodes

    def _node(self, offset: int, depth: int) -> tuple[FbxNode | None, int]:
        """Parse the record at ``offset``: (node or None for the null terminator, end offset)."""
        if depth > MAX_NODE_DEPTH:
            raise self.fail(f"node nesting deeper than {MAX_NODE_DEPTH} at byte {offset}")
        if offset + self.header.size > self.size:
            raise self.fail(f"truncated file: record header at byte {offset} runs past the end ({self.size} bytes)")
        end, num_props, props_len, name_len = self.header.unpack_from(self.data, offset)
        if end == 0 and num_props == 0 and props_len == 0 and name_len == 0:
            return None, offset + self.header.size  # null record: a header of zeros
        pos = offset + self.header.size
        if end > self.size or end < pos + name_len + props_len:
            raise self.fail(f"record at byte {offset} has an out-of-range end offset {end} (file is {self.size} bytes)")
        name = self.data[pos : pos + name_len].decode("latin-1")
        pos += name_len
        props_end = pos + props_len
        if num_props > props_len:
            raise self.fail(f"record {name!r} at byte {offset} claims {num_props} properties in {props_len} bytes")
        props = []
        for _ in range(num_props):
            value, pos = self._prop(pos, props_end, name)
            props.append(value)
        if pos != props_end:
            raise self.fail(f"record {name!r} at byte {offset}: property list length mismatch")
        children: list[FbxNode] = []
        while pos < end:
            child, pos = self._node(pos, depth + 1)
            if child is None:
                break
            children.append(child)
        if pos != end:
            raise self.fail(f"record {name!r} at byte {offset}: children end at {pos}, record says {end}")
        return FbxNode(name, props, children), end

    def _prop(self, pos: int, limit: int, owner: str) -> tuple[Any, int]:
        """Parse one property value starting at ``pos`` (not past ``limit``)."""
        data = self.data
        if pos >= limit:
            raise self.fail(f"record {owner!r}: property data runs past its list at byte {pos}")
        code = chr(data[pos])
        pos += 1
        if code in _SCALAR_TYPES:
            fmt = _SCALAR_TYPES[code]
            size = struct.calcsize(fmt)
            if pos + size > limit:
                raise self.fail(f"record {owner!r}: truncated {code} property at byte {pos}")
            return struct.unpack_from(fmt, data, pos)[0], pos + size
        if code in _ARRAY_TYPES:
            if pos + 12 > limit:
                raise self.fail(f"record {owner!r}: truncated array header at byte {pos}")
            count, encoding, comp_len = struct.unpack_from("<III", data, pos)
            pos += 12
            dtype, item = _ARRAY_TYPES[code]
            guard_allocation(self.source, count, item, f"array element ({owner})")
            if pos + comp_len > limit:
                raise self.fail(f"record {owner!r}: array data at byte {pos} runs past the end ({comp_len} bytes)")
            raw = data[pos : pos + comp_len]
            if encoding == 1 and count == 0:
                raw = b""  # decompress(max_length=0) would mean "no limit"
            elif encoding == 1:
                try:
                    # Cap the output so a zip bomb cannot exceed the declared size.
                    inflater = zlib.decompressobj()
                    raw = inflater.decompress(raw, count * item)
                except zlib.error as exc:
                    raise self.fail(f"record {owner!r}: corrupt zlib array data at byte {pos} ({exc})") from exc
            elif encoding != 0:
                raise self.fail(f"record {owner!r}: unknown array encoding {encoding} at byte {pos}")
            if len(raw) != count * item:
                raise self.fail(f"record {owner!r}: array holds {len(raw)} bytes, expected {count * item}")
            arr = np.frombuffer(raw, dtype=dtype, count=count)
            return (arr.astype(bool) if code == "b" else arr.copy()), pos + comp_len
        if code in ("S", "R"):
            if pos + 4 > limit:
                raise self.fail(f"record {owner!r}: truncated string header at byte {pos}")
            length = struct.unpack_from("<I", data, pos)[0]
            pos += 4
            if pos + length > limit:
                raise self.fail(f"record {owner!r}: string at byte {pos} runs past the end ({length} bytes)")
            raw = bytes(data[pos : pos + length])
            return (raw.decode("utf-8", errors="replace") if code == "S" else raw), pos + length
        raise self.fail(f"record {owner!r}: unknown property type {code!r} at byte {pos - 1}")


def parse_fbx_nodes(path: str | os.PathLike[str]) -> tuple[int, list[FbxNode]]:
    """Read a binary FBX file's node tree.

    Returns
    -------
    version : int, e.g. 7400
    nodes : the top-level records (``FBXHeaderExtension``, ``Objects``, ``Connections``...)
    """
    source = str(path)
    data = read_regular_file(path)
    if not data:
        raise InputError(source, "empty file")
    head = data[:1024].lstrip(b"\xef\xbb\xbf \t\r\n")
    if not data.startswith(BINARY_MAGIC[:18]) and (head.startswith(b";") or b"FBXHeaderExtension" in head):
        raise InputError(source, "ASCII FBX is not supported (only binary FBX files are read)")
    return _BinaryReader(data, source).parse()
