"""Skeleton-space edits keep bone lengths and change only the joints they should."""

from __future__ import annotations

import numpy as np
import pytest

from skelgen4d.data_schemas.errors import InputError
from skelgen4d.tasks import edit
from skelgen4d.tasks.zoo import make_creature


@pytest.fixture(scope="module")
def human():
    return make_creature("biped", seed=0, vertices=300)


def bone_lengths(motion):
    pos = motion.global_positions()
    child = np.flatnonzero(motion.parents >= 0)
    return np.linalg.norm(pos[:, child] - pos[:, motion.parents[child]], axis=-1)


def upper_body_root(motion):
    return next(n for n in motion.joint_names if "spine" in n or "chest" in n)


def test_compose_takes_subtree_from_other(human):
    walk, wave = human.motions["walk"], human.motions["wave"]
    root = upper_body_root(walk)
    out = edit.compose(walk, wave, [root])
    mask = edit.subtree_joints(walk, [root])
    assert 0 < mask.sum() < walk.num_joints
    n = walk.frames
    looped = np.arange(n) % wave.frames
    np.testing.assert_allclose(out.local_rotations[:, mask], wave.local_rotations[looped][:, mask])
    np.testing.assert_allclose(out.global_positions()[:, ~mask], walk.global_positions()[:, ~mask])
    np.testing.assert_allclose(bone_lengths(out), bone_lengths(walk), atol=1e-9)


@pytest.mark.parametrize("around", ["rest", "mean"])
def test_rescale_amplitude(human, around):
    walk = human.motions["walk"]
    same = edit.rescale(walk, 1.0, around)
    np.testing.assert_allclose(same.global_positions(), walk.global_positions(), atol=1e-9)
    half = edit.rescale(walk, 0.5, around)
    np.testing.assert_allclose(bone_lengths(half), bone_lengths(walk), atol=1e-9)
    # Per-frame joint speed roughly halves.
    speed = lambda m: np.linalg.norm(np.diff(m.global_positions(), axis=0), axis=-1).mean()  # noqa: E731
    assert 0.3 < speed(half) / speed(walk) < 0.7
    if around == "rest":
        zero = edit.rescale(walk, 0.0, around)
        np.testing.assert_allclose(
            zero.local_rotations, np.broadcast_to(np.eye(3), zero.local_rotations.shape), atol=1e-9
        )


def test_freeze_and_replace(human):
    walk, wave = human.motions["walk"], human.motions["wave"]
    root = upper_body_root(walk)
    mask = edit.subtree_joints(walk, [root])
    held = edit.freeze(walk, [root], frame=3)
    np.testing.assert_allclose(
        held.local_rotations[:, mask],
        np.broadcast_to(walk.local_rotations[3, mask], held.local_rotations[:, mask].shape),
    )
    np.testing.assert_allclose(held.global_positions()[:, ~mask], walk.global_positions()[:, ~mask])
    replaced = edit.freeze(walk, [root], source=wave)
    np.testing.assert_allclose(
        replaced.local_rotations[:, mask], wave.local_rotations[np.arange(walk.frames) % wave.frames][:, mask]
    )
    for m in (held, replaced):
        np.testing.assert_allclose(bone_lengths(m), bone_lengths(walk), atol=1e-9)


def test_bad_edits_are_clear(human):
    walk = human.motions["walk"]
    with pytest.raises(InputError, match="no joint named nope"):
        edit.compose(walk, walk, ["nope"])
    other = make_creature("quadruped", seed=0, vertices=300).motions["walk"]
    with pytest.raises(InputError, match="different skeletons"):
        edit.compose(walk, other, [walk.joint_names[1]])
    with pytest.raises(InputError, match="out of range"):
        edit.freeze(walk, [walk.joint_names[1]], frame=10_000)
