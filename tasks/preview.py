"""Previews a person can look at without a 3D tool: the mesh and skeleton over time as GIF or PNG strip."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..data_schemas.atomic import atomic_path
from ..data_schemas.errors import InputError

MAX_DRAWN_FACES = 3000  # enough to read the shape; matplotlib slows down past a few thousand


def _view_axes(vertices: np.ndarray, follow: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Axis limits: (T, 3) centres and (3,) half-size, equal on all axes.

    Without ``follow`` one view covers every frame; with it each frame is centred on the body's
    horizontal middle (the vertical centre stays fixed, so sinking and rising show) and the size is
    the largest single-frame extent, so a creature that travels far stays large enough to see.
    """
    lo, hi = vertices.min(1), vertices.max(1)  # (T, 3) per frame
    if not follow:
        lo_all, hi_all = lo.min(0), hi.max(0)
        centre = np.broadcast_to((lo_all + hi_all) / 2, lo.shape)
        return centre, np.full(3, (hi_all - lo_all).max() / 2 * 1.05)
    centre = (lo + hi) / 2
    centre[:, 2] = (lo[:, 2].min() + hi[:, 2].max()) / 2  # axis 2 is the vertical one here
    half = max(float((hi - lo).max()) / 2 * 1.4, float(hi[:, 2].max() - lo[:, 2].min()) / 2 * 1.05)
    return centre, np.full(3, half)


def _grid_lines(centre: float, half: float, spacing: float) -> np.ndarray:
    """World-fixed grid positions inside ``centre +- half`` (the ground slides past a moving view)."""
    return np.arange(np.ceil((centre - half) / spacing), np.floor((centre + half) / spacing) + 1) * spacing


def render_frames(
    vertices: np.ndarray,
    faces: np.ndarray,
    joints: np.ndarray | None,
    parents: np.ndarray | None,
    frames: list[int],
    size: int = 320,
    up: int = 1,
    follow: bool = True,
) -> list[np.ndarray]:
    """Render selected frames to RGB images.

    Parameters
    ----------
    vertices : (T, N, 3); faces : (F, 3); joints : (T, J, 3) or None; parents : (J,) or None
    frames : indices to draw; up : the vertical axis (1 = Y-up, glTF's)
    follow : the view follows the body (see :func:`_view_axes`); the grid is fixed to the world,
        its spacing half the first frame's largest extent, so travel shows as the ground sliding by

    Every frame shows the ground (a grid at the first frame's lowest point, where the creature
    stands) and, with joints, the root's path over the ground up to that frame, so travel and any
    sinking or floating are visible.

    Returns
    -------
    list of (size, size, 3) uint8 images
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    order = [a for a in (0, 2, 1) if a != up][:2] + [up]  # matplotlib draws its z axis upwards
    v = vertices[..., order]
    centres, half = _view_axes(v, follow)
    ground = float(v[0, :, 2].min())
    spacing = max(float(np.ptp(v[0], axis=0).max()) / 2, 1e-9)
    drawn = faces[:: max(1, len(faces) // MAX_DRAWN_FACES)] if len(faces) else faces
    images = []
    fig = plt.figure(figsize=(size / 80, size / 80), dpi=80)
    for t in frames:
        centre = centres[t]
        fig.clf()
        ax = fig.add_subplot(projection="3d")
        if len(drawn):
            ax.add_collection3d(
                Poly3DCollection(
                    v[t][drawn], facecolor=(0.55, 0.7, 0.9, 0.35), edgecolor=(0.3, 0.4, 0.6, 0.15), linewidth=0.2
                )
            )
        else:
            ax.scatter(*v[t, :: max(1, v.shape[1] // 2000)].T, s=0.5, alpha=0.4)
        y_span = [centre[1] - half[1], centre[1] + half[1]]
        x_span = [centre[0] - half[0], centre[0] + half[0]]
        for x in _grid_lines(centre[0], half[0], spacing):  # the ground grid, fixed to the world
            ax.plot([x, x], y_span, [ground, ground], color="0.6", linewidth=0.5)
        for y in _grid_lines(centre[1], half[1], spacing):
            ax.plot(x_span, [y, y], [ground, ground], color="0.6", linewidth=0.5)
        if joints is not None:
            path = joints[: t + 1, 0][..., order].astype(np.float64)
            outside = (np.abs(path[:, :2] - centre[:2]) > half[:2]).any(-1)
            path[outside] = np.nan  # matplotlib's 3D axes do not clip: break the line where it leaves the view
            ax.plot(path[:, 0], path[:, 1], np.full(len(path), ground), color="forestgreen", linewidth=1.5)
        if joints is not None and parents is not None:
            j = joints[t][..., order]
            for child, parent in enumerate(parents):
                if parent >= 0:
                    ax.plot(*np.stack([j[parent], j[child]]).T, color="crimson", linewidth=1.5)
            ax.scatter(*j.T, color="black", s=4)
        for axis, set_lim in zip(range(3), (ax.set_xlim, ax.set_ylim, ax.set_zlim)):
            set_lim(centre[axis] - half[axis], centre[axis] + half[axis])
        ax.set_axis_off()
        ax.set_title(f"frame {t}", fontsize=8)
        fig.canvas.draw()
        images.append(np.asarray(fig.canvas.buffer_rgba())[..., :3].copy())
    plt.close(fig)
    return images


def write_preview(
    path: str | os.PathLike[str],
    vertices: np.ndarray,
    faces: np.ndarray,
    joints: np.ndarray | None = None,
    parents: np.ndarray | None = None,
    fps: float = 30.0,
    max_frames: int = 48,
) -> Path:
    """An animated GIF (``.gif``) or a strip of frames (``.png``), written atomically."""
    from PIL import Image

    path = Path(path)
    count = vertices.shape[0]
    if path.suffix.lower() == ".gif":
        step = max(1, int(np.ceil(count / max_frames)))
        frames = list(range(0, count, step))
        images = [Image.fromarray(im) for im in render_frames(vertices, faces, joints, parents, frames)]
        with atomic_path(path) as tmp:
            images[0].save(
                tmp, format="GIF", save_all=True, append_images=images[1:], duration=int(1000 * step / fps), loop=0
            )
    elif path.suffix.lower() == ".png":
        frames = sorted(set(np.linspace(0, count - 1, min(6, count)).round().astype(int).tolist()))
        strip = np.concatenate(render_frames(vertices, faces, joints, parents, frames), axis=1)
        with atomic_path(path) as tmp:
            Image.fromarray(strip).save(tmp, format="PNG")
    else:
        raise InputError(path, "preview must be .gif or .png")
    return path
