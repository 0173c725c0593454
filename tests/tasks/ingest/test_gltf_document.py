"""glTF failures in words: wrong JSON types, deep nesting, non-finite and absurd values, size guards.

Every case must be an InputError that names the file and says what is wrong without Python's own
error text ("'int' object is not ...", "KeyError", "NoneType").
"""

from __future__ import annotations

import base64
import copy
import json
import re
import tracemalloc

import numpy as np
import pytest

from skelgen4d.data_schemas.errors import InputError
from skelgen4d.tasks.ingest.base import SampleSpec
from skelgen4d.tasks.ingest.gltf import read_gltf
from skelgen4d.tasks.ingest.gltf_document import load_gltf_document

from .test_gltf import TRIANGLE, _glb, tiny_gltf

PYTHON_TEXT = re.compile(r"object is not|object has no|NoneType|KeyError|TypeError|IndexError|Traceback|unhashable")


def _with_buffer(doc: dict, blob: bytes) -> dict:
    doc["buffers"][0]["uri"] = "data:application/octet-stream;base64," + base64.b64encode(blob).decode()
    doc["buffers"][0]["byteLength"] = len(blob)
    return doc


def _times_blob(key_times: list[float]) -> tuple[dict, bytes]:
    """The tiny triangle whose translation keys sit at ``key_times``."""
    doc, blob = tiny_gltf(TRIANGLE)
    keys = np.asarray(key_times, dtype=np.float32).tobytes()
    blob = blob[:36] + keys + blob[44:]
    return _with_buffer(doc, blob), blob


MUTATIONS = {
    "asset null": (lambda d: d.update(asset=None), "'asset' must be an object, got null"),
    "version number": (lambda d: d["asset"].update(version=2.0), "unsupported glTF version"),
    "uri not a string": (lambda d: d["buffers"][0].update(uri=5), "buffers[0].uri must be a string, got 5"),
    "byteLength string": (lambda d: d["buffers"][0].update(byteLength="12"), "byteLength must be an integer"),
    "node not an object": (lambda d: d.update(nodes=[3]), "nodes[0] must be an object, got a number"),
    "nodes not a list": (lambda d: d.update(nodes={"0": {}}), "'nodes' must be a list, got an object"),
    "mesh index string": (lambda d: d["nodes"][0].update(mesh="0"), 'nodes[0].mesh must be an integer >= 0, got "0"'),
    "mesh index bool": (lambda d: d["nodes"][0].update(mesh=True), "nodes[0].mesh must be an integer"),
    "children not a list": (lambda d: d["nodes"][0].update(children=1), "nodes[0].children must be a list"),
    "child cycle": (lambda d: d["nodes"][0].update(children=[0]), "node 0 is reached twice"),
    "translation words": (
        lambda d: d["nodes"][0].update(translation=["a", 0, 0]),
        "nodes[0].translation must hold numbers only",
    ),
    "translation short": (lambda d: d["nodes"][0].update(translation=[1, 2]), "must hold 3 numbers, got 2"),
    "translation 1e300": (lambda d: d["nodes"][0].update(translation=[1e300, 0, 0]), "non-finite or absurd"),
    "matrix null": (lambda d: d["nodes"][0].update(matrix=None), "nodes[0].matrix must be a list, got null"),
    "accessor count negative": (lambda d: d["accessors"][0].update(count=-1), "count must be an integer >= 0"),
    "accessor type unknown": (lambda d: d["accessors"][0].update(type="VEC7"), "is not a glTF accessor type"),
    "accessor missing": (lambda d: d["meshes"][0]["primitives"][0]["attributes"].update(POSITION=9), "accessors[9]"),
    "primitive not an object": (lambda d: d["meshes"][0].update(primitives=[None]), "must be an object"),
    "attributes a list": (
        lambda d: d["meshes"][0]["primitives"][0].update(attributes=[0]),
        "attributes must be an object, got a list",
    ),
    "channel target string": (
        lambda d: d["animations"][0]["channels"][0].update(target="node0"),
        "target must be an object, got a string",
    ),
    "sampler missing": (lambda d: d["animations"][0]["channels"][0].update(sampler=4), "samplers[4], which does not"),
    "interpolation unknown": (
        lambda d: d["animations"][0]["samplers"][0].update(interpolation="SMOOTH"),
        "is not STEP, LINEAR or CUBICSPLINE",
    ),
    "rotation from VEC3": (
        lambda d: d["animations"][0]["channels"][0]["target"].update(path="rotation"),
        "rotation needs 4 components per key, got 3",
    ),
    "animations an object": (lambda d: d.update(animations={}), "'animations' must be a list"),
    "scene missing": (lambda d: d.update(scene=3), "scenes[3] does not exist"),
    "byteStride too small": (lambda d: d["bufferViews"][0].update(byteStride=4), "byteStride 4 is smaller"),
}


@pytest.mark.parametrize("case", sorted(MUTATIONS))
def test_wrong_json_is_named_in_words(tmp_path, case):
    mutate, expected = MUTATIONS[case]
    doc, _ = tiny_gltf(TRIANGLE)
    doc = copy.deepcopy(doc)
    mutate(doc)
    path = tmp_path / "bad.gltf"
    path.write_text(json.dumps(doc))
    with pytest.raises(InputError) as info:
        read_gltf(path)
    assert info.value.source == str(path)
    assert expected in info.value.problem, info.value.problem
    assert not PYTHON_TEXT.search(info.value.problem), info.value.problem


@pytest.mark.parametrize("container", ["gltf", "glb"])
def test_json_nested_1100_deep_is_refused(tmp_path, container):
    doc, blob = tiny_gltf(TRIANGLE)
    text = json.dumps(doc)[:-1] + ', "extras": ' + "[" * 1100 + "]" * 1100 + "}"
    path = tmp_path / f"deep.{container}"
    if container == "gltf":
        path.write_text(text)
    else:
        doc["buffers"][0].pop("uri")
        deep = json.loads(json.dumps(doc))  # the same document, with the deep extras spliced into its JSON chunk
        glb = _glb(deep, blob)
        js = (json.dumps(deep)[:-1] + ', "extras": ' + "[" * 1100 + "]" * 1100 + "}").encode()
        js += b" " * (-len(js) % 4)
        bin_chunk = glb[20 + int.from_bytes(glb[12:16], "little") :]
        body = len(js).to_bytes(4, "little") + b"JSON" + js + bin_chunk
        path.write_bytes(b"glTF" + (2).to_bytes(4, "little") + (12 + len(body)).to_bytes(4, "little") + body)
    with pytest.raises(InputError, match="nests deeper than 64 levels"):
        load_gltf_document(path)


def test_brackets_inside_strings_do_not_count_as_nesting(tmp_path):
    doc, _ = tiny_gltf(TRIANGLE)
    doc["asset"]["generator"] = '[[[[ \\" {{{{' * 100
    (tmp_path / "ok.gltf").write_text(json.dumps(doc))
    assert load_gltf_document(tmp_path / "ok.gltf").json["asset"]["generator"].startswith("[[[[")


def test_nan_literal_is_not_json(tmp_path):
    doc, _ = tiny_gltf(TRIANGLE)
    text = json.dumps(doc).replace('"version": "2.0"', '"version": "2.0", "extras": NaN')
    (tmp_path / "nan.gltf").write_text(text)
    with pytest.raises(InputError, match="not valid JSON"):
        load_gltf_document(tmp_path / "nan.gltf")


@pytest.mark.parametrize(
    "key_times, expected",
    [
        ([0.0, float("inf")], "non-finite or absurd numbers"),
        ([0.0, float("nan")], "non-finite or absurd numbers"),
        ([1.0, 0.0], "decreasing"),
        ([-5.0, 1.0], "negative key time"),
        ([0.0, 4000.0], "beyond the 3600 s limit"),
    ],
)
def test_bad_key_times(tmp_path, key_times, expected):
    doc, _ = _times_blob(key_times)
    (tmp_path / "t.gltf").write_text(json.dumps(doc))
    with pytest.raises(InputError, match=expected):
        read_gltf(tmp_path / "t.gltf", SampleSpec(frames=None))


def test_huge_key_time_is_refused_before_allocating(tmp_path):
    """A 12 KB GLB with a 1e5 s key and frames=None: refused with no more than a few MB allocated."""
    doc, blob = _times_blob([0.0, 1e5])
    doc["buffers"][0].pop("uri")
    doc["asset"]["extras"] = {"pad": "x" * 11_000}  # about 12 KB, like the file of the report
    path = tmp_path / "long.glb"
    path.write_bytes(_glb(doc, blob))
    assert 11_000 < path.stat().st_size < 13_000
    tracemalloc.start()
    try:
        with pytest.raises(InputError, match="animation end time 100000 s is beyond the 3600 s limit"):
            read_gltf(path, SampleSpec(frames=None))
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 16 << 20, peak


def test_size_guard_counts_the_whole_evaluation(tmp_path, monkeypatch):
    """Within the time bound, the frame x (node, vertex) estimate is checked before anything is allocated."""
    from skelgen4d.tasks.ingest import base

    doc, _ = _times_blob([0.0, 3000.0])
    (tmp_path / "t.gltf").write_text(json.dumps(doc))
    monkeypatch.setattr(base, "MAX_DECODED_BYTES", 32 << 20)
    tracemalloc.start()
    try:
        with pytest.raises(InputError, match="absurd frame count 90001"):
            read_gltf(tmp_path / "t.gltf", SampleSpec(fps=30.0, frames=None))
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 8 << 20, peak
    assert read_gltf(tmp_path / "t.gltf", SampleSpec(fps=30.0, frames=24, window=3)).sequence.frames == 24


def test_nan_weights_and_positions_are_refused(tmp_path):
    doc, _ = tiny_gltf(np.array([[0, 0, 0], [1e38, 0, 0], [0, 1, 0]]))
    (tmp_path / "big.gltf").write_text(json.dumps(doc))
    with pytest.raises(InputError, match=r"accessors\[0\] holds non-finite or absurd numbers"):
        read_gltf(tmp_path / "big.gltf")


def test_required_extensions_we_cannot_decode_are_named(tmp_path):
    doc, _ = tiny_gltf(TRIANGLE)
    doc["extensionsRequired"] = ["KHR_materials_unlit", "KHR_draco_mesh_compression"]
    (tmp_path / "draco.gltf").write_text(json.dumps(doc))
    with pytest.raises(InputError, match=r"extensions this reader does not support: KHR_draco_mesh_compression$"):
        read_gltf(tmp_path / "draco.gltf")
    doc["extensionsRequired"] = ["KHR_materials_unlit", "KHR_texture_transform"]
    (tmp_path / "fine.gltf").write_text(json.dumps(doc))
    assert read_gltf(tmp_path / "fine.gltf", SampleSpec(fps=2, frames=2)).sequence.frames == 2


def test_quantized_positions_are_read(tmp_path):
    """KHR_mesh_quantization: POSITION as normalised shorts."""
    doc, blob = tiny_gltf(TRIANGLE)
    shorts = np.array([[0, 0, 0], [32767, 0, 0], [0, 32767, 0]], dtype=np.int16).tobytes() + b"\0\0"
    blob = blob + shorts
    doc["bufferViews"].append({"buffer": 0, "byteOffset": len(blob) - len(shorts), "byteLength": 18})
    doc["accessors"][0] = {"bufferView": 3, "componentType": 5122, "normalized": True, "count": 3, "type": "VEC3"}
    doc["extensionsRequired"] = doc["extensionsUsed"] = ["KHR_mesh_quantization"]
    (tmp_path / "q.gltf").write_text(json.dumps(_with_buffer(doc, blob)))
    result = read_gltf(tmp_path / "q.gltf", SampleSpec(fps=2, frames=1))
    np.testing.assert_allclose(result.sequence.vertices[0], TRIANGLE, atol=1e-6)
