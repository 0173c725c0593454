"""Fuzz every reader with a fixed seed: a few hundred mutants of the shared assets of every format.

Each mutant must either read into finite arrays or fail with an InputError that names the file in
words (no Python error text); none may hang (an alarm fails the test after PER_FILE_SECONDS) or take
memory beyond the size guard (lowered here to GUARD_BYTES; the process's peak RSS may grow by at most
RSS_GROWTH_BYTES over the whole run).
"""

from __future__ import annotations

import json
import re
import resource
import signal
import struct
import time

import numpy as np

from skelgen4d.data_schemas.errors import InputError
from skelgen4d.tasks.ingest import base
from skelgen4d.tasks.ingest.base import SampleSpec
from skelgen4d.tasks.ingest.bvh import read_bvh
from skelgen4d.tasks.ingest.clips import list_clips
from skelgen4d.tasks.ingest.fbx import read_fbx
from skelgen4d.tasks.ingest.gltf import read_gltf
from skelgen4d.tasks.ingest.meshseq import read_mesh_folder, read_mesh_frame, read_pc2

from . import fuzz_mutators as mut
from .test_fbx import _fbx_file, _skinned_scene

SEED = 20261216
PER_FILE_SECONDS = 10
GUARD_BYTES = 256 << 20
RSS_GROWTH_BYTES = 1 << 30
PYTHON_TEXT = re.compile(r"object is not|object has no|NoneType|KeyError|TypeError|IndexError|Traceback|unhashable")

GLTF_ASSETS = [
    "gltf/RiggedSimple.glb",
    "gltf/AnimatedMorphCube.glb",
    "gltf/BoxAnimated.glb",
    "gltf/Fox.glb",
    "real/Flamingo.glb",
]
FBX_ASSETS = ["fbx/ufbx/max_transformed_skin_7500_binary.fbx", "fbx/assimp/huesitos.fbx"]
BOX = "mesh_sequences/ufbx_max_cache_box"
PC2_ASSET = f"{BOX}/max_cache_box_7500_binary_fpc/max_cache_box.pc2"
OBJ_ASSET = f"{BOX}/max_cache_box_44.obj"
PER_ASSET = 40


class Hang(Exception):
    pass


def _alarm(signum, frame):
    raise Hang(f"a reader ran longer than {PER_FILE_SECONDS} s")


def _short_bvh(path) -> bytes:
    """CMU 01_01 with its first 30 frames (the whole file would dominate the run)."""
    text = path.read_bytes()
    head, body = text.split(b"MOTION", 1)
    lines = body.strip().split(b"\n")
    frames = [line for line in lines[2:] if line.strip()][:30]
    return head + b"MOTION\nFrames: 30\nFrame Time: 0.008333\n" + b"\n".join(frames) + b"\n"


def _mutants(shared_file) -> list[tuple[str, str, bytes]]:
    """(label, suffix, bytes) of every mutant, in a fixed order from the fixed seed."""
    rng = np.random.default_rng(SEED)
    out = []
    for relative in GLTF_ASSETS + ["gltf/SimpleSkin.gltf"]:
        data = shared_file(relative).read_bytes()
        glb = data[:4] == b"glTF"
        for k in range(PER_ASSET):
            kind = k % 5
            if kind == 0:
                blob = mut.flip_bytes(data, rng)
            elif kind == 1:
                blob = mut.truncate(data, rng)
            elif kind in (2, 3):
                doc, chunk = mut.split_glb(data) if glb else (json.loads(data), b"")
                text = json.dumps(mut.swap_json(doc, rng)) if kind == 2 else mut.nest_json(doc, rng)
                blob = mut.join_glb(text, chunk) if glb else text.encode()
            else:
                # binary: poison floats in the BIN chunk; text glTF: swap numbers in its JSON
                blob = mut.write_floats(data, rng, mut.glb_bin_start(data)) if glb else mut.swap_numbers(data, rng)
            out.append((f"{relative}#{k}", ".glb" if glb else ".gltf", blob))
    for relative in FBX_ASSETS:
        data = shared_file(relative).read_bytes()
        for k in range(PER_ASSET):
            mutate = (mut.flip_bytes, mut.truncate, lambda d, r: mut.write_floats(d, r, 27))[k % 3]
            out.append((f"{relative}#{k}", ".fbx", mutate(data, rng)))
    for k in range(PER_ASSET):  # semantic damage: values of a well-formed skinned FBX
        records = mut.swap_fbx_records(_skinned_scene([1.755, 0.5, 1.0], [0.5, 0.5, 0.0]), rng, 1 + k % 3)
        try:
            blob = _fbx_file(records, 7400 + 100 * (k % 2))
        except (struct.error, OverflowError, ValueError):  # a swap the test writer cannot encode
            continue
        out.append((f"synthetic skinned fbx#{k}", ".fbx", blob))
    bvh = _short_bvh(shared_file("bvh/cmu/01_01.bvh"))
    for k in range(PER_ASSET):
        mutate = (mut.flip_bytes, mut.truncate, mut.swap_numbers, mut.drop_lines)[k % 4]
        out.append((f"bvh/cmu/01_01.bvh#{k}", ".bvh", mutate(bvh, rng)))
    pc2 = shared_file(PC2_ASSET).read_bytes()
    for k in range(PER_ASSET):
        mutate = (mut.flip_bytes, mut.truncate, mut.write_floats, lambda d, r: mut.write_floats(d[:32], r) + d[32:])[
            k % 4
        ]
        out.append((f"{PC2_ASSET}#{k}", ".pc2", mutate(pc2, rng)))
    obj = shared_file(OBJ_ASSET).read_bytes()
    for k in range(PER_ASSET):
        mutate = (mut.flip_bytes, mut.truncate, mut.swap_numbers, mut.drop_lines)[k % 4]
        out.append((f"{OBJ_ASSET}#{k}", ".obj", mutate(obj, rng)))
    return out


def _finite(result) -> None:
    """Every float array of a read result is finite."""
    arrays = [result.sequence.vertices, result.sequence.times]
    if result.rig is not None:
        arrays += [result.rig.bind_matrices, result.rig.rest_vertices, result.rig.weights]
    if result.motion is not None:
        arrays += [result.motion.offsets, result.motion.local_rotations, result.motion.local_translations]
    for array in arrays:
        assert np.isfinite(array).all()


def _read(path, suffix: str, spec: SampleSpec) -> None:
    if suffix in (".glb", ".gltf"):
        list_clips(path)
        _finite(read_gltf(path, spec))
    elif suffix == ".fbx":
        list_clips(path)
        _finite(read_fbx(path, spec))
    elif suffix == ".bvh":
        list_clips(path)
        motion = read_bvh(path)
        for array in (motion.offsets, motion.local_rotations, motion.local_translations):
            assert np.isfinite(array).all()
    elif suffix == ".pc2":
        list_clips(path)
        _finite(read_pc2(path, spec=spec))
    else:
        vertices, faces = read_mesh_frame(path)
        assert np.isfinite(vertices).all() and (faces >= 0).all()
        folder = path.parent / "frames"
        folder.mkdir(exist_ok=True)
        (folder / "0.obj").write_bytes(path.read_bytes())
        _finite(read_mesh_folder(folder, spec))


def test_fuzz_every_reader(shared_file, tmp_path, monkeypatch):
    monkeypatch.setattr(base, "MAX_DECODED_BYTES", GUARD_BYTES)
    mutants = _mutants(shared_file)
    assert len(mutants) >= 300
    previous = signal.signal(signal.SIGALRM, _alarm)
    rss_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    outcomes = {"read": 0, "refused": 0}
    slowest = (0.0, "")
    try:
        for i, (label, suffix, data) in enumerate(mutants):
            folder = tmp_path / f"m{i}"
            folder.mkdir()
            path = folder / f"mutant{suffix}"
            path.write_bytes(data)
            spec = SampleSpec(frames=None) if i % 2 else SampleSpec(frames=24, window=int(i % 3 == 0))
            start = time.perf_counter()
            signal.alarm(PER_FILE_SECONDS)
            try:
                _read(path, suffix, spec)
                outcomes["read"] += 1
            except InputError as exc:
                outcomes["refused"] += 1
                assert str(folder) in exc.source, (label, str(exc))  # the mutant, or its frame folder
                assert not PYTHON_TEXT.search(exc.problem), (label, exc.problem)
            finally:
                signal.alarm(0)
            slowest = max(slowest, (time.perf_counter() - start, label))
    finally:
        signal.signal(signal.SIGALRM, previous)
    growth = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 - rss_before
    print(f"fuzz: {len(mutants)} mutants, {outcomes}, slowest {slowest[0]:.2f} s ({slowest[1]}), +{growth >> 20} MiB")
    assert growth < RSS_GROWTH_BYTES, growth
    assert outcomes["read"] > 0 and outcomes["refused"] > 0  # the mutants are neither all harmless nor all fatal
