"""Previews (tasks/preview.py): the view follows a creature that travels, so it stays large enough to see."""

from __future__ import annotations

import numpy as np

from skelgen4d.tasks.preview import render_frames

# A unit box (8 corners, 12 triangles) sliding 20 box lengths along +X over 11 frames.
_CORNERS = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], dtype=np.float64)
_FACES = np.array(
    [[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1], [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4]]
    + [[1, 5, 7], [1, 7, 3]]
)


def _drawn_extent(image: np.ndarray) -> int:
    """Width in pixels of what is drawn in the box's colour (bluish: blue channel well above red)."""
    blue = image[..., 2].astype(int) - image[..., 0].astype(int) > 30
    cols = np.flatnonzero(blue.any(0))
    return int(cols.max() - cols.min() + 1) if cols.size else 0


def test_the_view_follows_a_travelling_body_and_a_fixed_view_shows_it_small():
    vertices = _CORNERS[None] + np.linspace(0, 20, 11)[:, None, None] * np.array([1.0, 0.0, 0.0])
    joints = vertices[:, :1]  # the root: one corner
    follow = render_frames(vertices, _FACES, joints, np.array([-1]), [0, 10], size=160, follow=True)
    fixed = render_frames(vertices, _FACES, joints, np.array([-1]), [0, 10], size=160, follow=False)
    assert all(im.shape == (160, 160, 3) for im in follow + fixed)
    first, last = (_drawn_extent(im) for im in follow)
    assert first > 20 and abs(last - first) <= 0.2 * first  # as large at the end as at the start
    assert _drawn_extent(fixed[-1]) < 0.5 * last  # one view over the whole path: a speck
