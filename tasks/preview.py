"""Previews a person can look at without a 3D tool: the mesh and skeleton over time as GIF or PNG strip."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..data_schemas.atomic import atomic_path
from ..data_schemas.errors import InputError

MAX_DRAWN_FACES = 3000  # enough to read the shape; matplotlib slows down past a few thousand


def _view_axes(vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Axis limits (3,) centre and half-size covering every frame, equal on all axes."""
    lo, hi = vertices.reshape(-1, 3).min(0), vertices.reshape(-1, 3).max(0)
    return (lo + hi) / 2, np.full(3, (hi - lo).max() / 2 * 1.05)


def render_frames(
    vertices: np.ndarray,
    faces: np.ndarray,
    joints: np.ndarray | None,
    parents: np.ndarray | None,
    frames: list[int],
    size: int = 320,
    up: int = 1,
) -> list[np.ndarray]:
    """Render selected frames to RGB images.

    Parameters
    ----------
    vertices : (T, N, 3); faces : (F, 3); joints : (T, J, 3) or None; parents : (J,) or None
    frames : indices to draw; up : the vertical axis (1 = Y-up, glTF's)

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
    centre, half = _view_axes(v)
    ground = float(v[0, :, 2].min())
    grid = np.linspace(-1.0, 1.0, 5)
    drawn = faces[:: max(1, len(faces) // MAX_DRAWN_FACES)] if len(faces) else faces
    images = []
    fig = plt.figure(figsize=(size / 80, size / 80), dpi=80)
    for t in frames:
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
        for g in grid:  # the ground grid over the view's extent
            x = centre[0] + g * half[0]
            y = centre[1] + g * half[1]
            ax.plot([x, x], [centre[1] - half[1], centre[1] + half[1]], [ground, ground], color="0.6", linewidth=0.5)
            ax.plot([centre[0] - half[0], centre[0] + half[0]], [y, y], [ground, ground], color="0.6", linewidth=0.5)
        if joints is not None:
            path = joints[: t + 1, 0][..., order]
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
