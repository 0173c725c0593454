"""InputError: one line naming the file and the problem, intact across processes."""

from __future__ import annotations

import pickle
from concurrent.futures import ProcessPoolExecutor

import pytest

from skelgen4d.data_schemas.errors import InputError


def _fail(path: str) -> None:
    raise InputError(path, "nodes[3] must be an object, got a number")


def test_message_and_fields():
    error = InputError("a/b.glb", "empty file")
    assert str(error) == "a/b.glb: empty file" and error.source == "a/b.glb" and error.problem == "empty file"
    assert isinstance(error, ValueError)


def test_survives_pickling_and_process_pools():
    copy = pickle.loads(pickle.dumps(InputError("x.fbx", "truncated")))
    assert (copy.source, copy.problem, str(copy)) == ("x.fbx", "truncated", "x.fbx: truncated")
    with ProcessPoolExecutor(1) as pool, pytest.raises(InputError) as info:
        pool.submit(_fail, "m.glb").result()
    assert info.value.source == "m.glb" and info.value.problem.startswith("nodes[3]")
