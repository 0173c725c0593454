"""Mutators for the reader fuzz test: byte flips, truncations, JSON value and type swaps, huge numbers.

Each mutator takes the original bytes and a numpy Generator and returns mutated bytes; everything is
driven by the generator, so a fixed seed gives the same mutants on every run.
"""

from __future__ import annotations

import json
import re
import struct

import numpy as np

# Values a JSON field is swapped for: wrong types, out-of-range and absurd numbers.
JSON_SWAPS = [None, True, -1, 0, 7, 2**40, 1e300, -1e300, 1e-300, 3.4e38, "x", "", [], [1, 2], {}, {"a": None}]
# Tokens a number in a text format is swapped for.
TEXT_SWAPS = [b"nan", b"inf", b"-inf", b"1e300", b"-1e300", b"3.4e38", b"-1", b"0", b"99999999999", b"x", b""]
# float32 patterns written over binary data.
FLOAT_SWAPS = [np.nan, np.inf, -np.inf, 3.4e38, -3.4e38, 1e30, 1e-30, 0.0]


def flip_bytes(data: bytes, rng: np.random.Generator) -> bytes:
    """Overwrite 1-32 random bytes with random values."""
    out = bytearray(data)
    for pos in rng.integers(0, len(out), size=int(rng.integers(1, 33))):
        out[pos] = int(rng.integers(0, 256))
    return bytes(out)


def truncate(data: bytes, rng: np.random.Generator) -> bytes:
    """Cut the file at a random length (possibly to nothing)."""
    return data[: int(rng.integers(0, len(data)))]


def write_floats(data: bytes, rng: np.random.Generator, start: int = 0) -> bytes:
    """Overwrite 1-8 aligned float32 slots after ``start`` with NaN, infinities or huge values."""
    out = bytearray(data)
    slots = (len(out) - start) // 4
    for slot in rng.integers(0, max(slots, 1), size=int(rng.integers(1, 9))):
        value = FLOAT_SWAPS[int(rng.integers(len(FLOAT_SWAPS)))]
        pos = start + 4 * int(slot)
        out[pos : pos + 4] = struct.pack("<f", value)
    return bytes(out[: len(data)])


def _json_paths(value, path=()):
    yield path
    if isinstance(value, dict):
        for key, child in value.items():
            yield from _json_paths(child, (*path, key))
    elif isinstance(value, list):
        for index, child in enumerate(value[:50]):
            yield from _json_paths(child, (*path, index))


def swap_json(doc: dict, rng: np.random.Generator, count: int = 3) -> dict:
    """Replace ``count`` random values anywhere in the JSON tree by a wrong type or an absurd number."""
    doc = json.loads(json.dumps(doc))
    for _ in range(count):
        paths = [p for p in _json_paths(doc) if p]
        path = paths[int(rng.integers(len(paths)))]
        holder = doc
        for key in path[:-1]:
            holder = holder[key]
        holder[path[-1]] = JSON_SWAPS[int(rng.integers(len(JSON_SWAPS)))]
    return doc


def nest_json(doc: dict, rng: np.random.Generator) -> str:
    """The document's JSON text with a list nested 50-2,000 levels deep spliced in (json cannot write it)."""
    depth = int(rng.integers(50, 2000))
    text = json.dumps(doc)
    return text[:-1] + ', "extras": ' + "[" * depth + "]" * depth + "}"


_NUMBER = re.compile(rb"-?\d+(?:\.\d+)?(?:[eE][-+]?\d+)?")


def swap_numbers(data: bytes, rng: np.random.Generator) -> bytes:
    """Replace 1-6 numbers of a text file by NaN, infinities, huge values or garbage."""
    matches = list(_NUMBER.finditer(data))
    if not matches:
        return data
    chosen = sorted({int(i) for i in rng.integers(0, len(matches), size=int(rng.integers(1, 7)))}, reverse=True)
    out = data
    for i in chosen:
        m = matches[i]
        out = out[: m.start()] + TEXT_SWAPS[int(rng.integers(len(TEXT_SWAPS)))] + out[m.end() :]
    return out


def drop_lines(data: bytes, rng: np.random.Generator) -> bytes:
    """Delete 1-5 random lines of a text file."""
    lines = data.split(b"\n")
    for i in sorted({int(i) for i in rng.integers(0, len(lines), size=int(rng.integers(1, 6)))}, reverse=True):
        del lines[i]
    return b"\n".join(lines)


def glb_bin_start(data: bytes) -> int:
    """Byte offset of a GLB's BIN chunk data (after the JSON chunk and the BIN chunk header)."""
    return 20 + struct.unpack_from("<I", data, 12)[0] + 8


# Values an FBX record property is swapped for: (type code, value) pairs as the test writer takes them.
FBX_SWAPS = [
    ("D", float("nan")),
    ("D", float("inf")),
    ("D", 1e300),
    ("D", -1e300),
    ("L", -1),
    ("L", 2**62),
    ("I", -(2**31)),
    ("S", "x"),
]


def swap_fbx_records(records: list, rng: np.random.Generator, count: int = 3) -> list:
    """Swap ``count`` random properties of an FBX record tree (as the test writer takes it) for NaN,
    infinities, huge or negative numbers, strings, or arrays holding one such value."""
    records = json.loads(json.dumps(records))  # a deep copy (tuples become lists, which the writer accepts)
    slots = []

    def visit(record):
        _, props, children = record
        for i in range(len(props)):
            slots.append((props, i))
        for child in children:
            visit(child)

    for record in records:
        visit(record)
    for _ in range(count):
        props, i = slots[int(rng.integers(len(slots)))]
        value = props[i]
        if isinstance(value, list) and isinstance(value[1], list) and value[1]:  # an array: poison one element
            poison = [float("nan"), float("inf"), 1e300, -1e300, -1, 2**31 - 1][int(rng.integers(6))]
            if value[0] in "il":
                poison = int(poison) if np.isfinite(poison) and abs(poison) < 2**31 else -1
            value[1][int(rng.integers(len(value[1])))] = poison
        else:
            code, swap = FBX_SWAPS[int(rng.integers(len(FBX_SWAPS)))]
            props[i] = swap if code == "S" else [code, swap]  # the writer takes a plain str as a string
    return records


def split_glb(data: bytes) -> tuple[dict, bytes]:
    """(JSON, BIN chunk) of a GLB."""
    length = struct.unpack_from("<I", data, 12)[0]
    doc = json.loads(data[20 : 20 + length])
    return doc, data[20 + length + 8 :]


def join_glb(doc: dict | str, blob: bytes) -> bytes:
    """A GLB from a JSON document or its text (NaN allowed: json writes the literal) and a BIN chunk."""
    js = (doc if isinstance(doc, str) else json.dumps(doc)).encode()
    js += b" " * (-len(js) % 4)
    blob += b"\0" * (-len(blob) % 4)
    body = struct.pack("<II", len(js), 0x4E4F534A) + js + struct.pack("<II", len(blob), 0x004E4942) + blob
    return struct.pack("<4sII", b"glTF", 2, 12 + len(body)) + body
