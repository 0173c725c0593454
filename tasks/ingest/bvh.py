"""BVH reader: hierarchy and motion into a :class:`SkeletonMotion`.

Conventions (those of Blender and of Holden's widely used ``BVH.py``): rotation channels are Euler
angles in degrees applied in the order the file lists them, the first listed being the outermost
(``R = R_a0 R_a1 R_a2``); a joint's position channels, when present, replace its OFFSET as the local
translation. Any channel layout is accepted (3 or 6 channels per joint, in any order).
"""

from __future__ import annotations

import math
import os
import re
import warnings
from pathlib import Path

import numpy as np

from ...data_schemas.errors import InputError
from ...data_schemas.motion import SkeletonMotion
from ...models.transforms import euler_to_matrix
from .base import MAX_ABS_VALUE, MAX_CLIP_SECONDS, check_magnitude, guard_allocation
from .resources import read_regular_file

READER_VERSION = 2  # 2: non-finite and absurd offsets, frame times and clip lengths refused
POSITION_CHANNELS = {"Xposition": 0, "Yposition": 1, "Zposition": 2}
ROTATION_CHANNELS = {"Xrotation": "X", "Yrotation": "Y", "Zrotation": "Z"}


def read_bvh(path: str | os.PathLike[str], max_frames: int | None = None) -> SkeletonMotion:
    """Parse a BVH file.

    Parameters
    ----------
    path : the ``.bvh`` file
    max_frames : keep at most this many frames (None: all)

    Returns
    -------
    SkeletonMotion with (T, J, 3, 3) local rotations, (T, J, 3) local translations and fps from the
    file's Frame Time; End Sites are not joints.
    """
    path = Path(path)
    head, body = _sections(path)
    names, parents, offsets, channels = _parse_hierarchy(path, head)
    check_magnitude(str(path), np.asarray(offsets, dtype=np.float64), "a joint OFFSET")
    _, frame_time, values = _parse_motion(path, body, sum(len(c) for c in channels), max_frames)
    n_frames, n_joints = values.shape[0], len(names)
    rotations = np.broadcast_to(np.eye(3), (n_frames, n_joints, 3, 3)).copy()
    translations = np.broadcast_to(np.asarray(offsets), (n_frames, n_joints, 3)).copy()
    orders = []
    column = 0
    for j, joint_channels in enumerate(channels):
        cols = np.arange(column, column + len(joint_channels))
        column += len(joint_channels)
        rot_cols = [c for c, name in zip(cols, joint_channels) if name in ROTATION_CHANNELS]
        order = "".join(ROTATION_CHANNELS[n] for n in joint_channels if n in ROTATION_CHANNELS)
        orders.append(order)
        if order:
            rotations[:, j] = euler_to_matrix(values[:, rot_cols], order)
        pos = [(c, POSITION_CHANNELS[n]) for c, n in zip(cols, joint_channels) if n in POSITION_CHANNELS]
        for c, axis in pos:
            translations[:, j, axis] = values[:, c]
    return SkeletonMotion(
        names,
        np.array(parents),
        np.array(offsets),
        rotations,
        translations,
        fps=1.0 / frame_time,
        channel_orders=orders,
    )


def _sections(path: Path) -> tuple[str, str]:
    """The HIERARCHY and MOTION text of a BVH file (read as a regular file, never blocking)."""
    text = read_regular_file(path).decode("utf-8", errors="replace")
    if not text.strip():
        raise InputError(path, "empty file")
    head, sep, body = text.partition("MOTION")
    if not head.lstrip().startswith("HIERARCHY"):
        raise InputError(path, "not a BVH file (no HIERARCHY header)")
    if not sep:
        raise InputError(path, "no MOTION section (truncated?)")
    return head, body


def read_bvh_timing(path: str | os.PathLike[str]) -> tuple[int, float]:
    """(frame count, frame time in seconds) from a BVH's MOTION header, without parsing the frames."""
    path = Path(path)
    _, body = _sections(path)
    return _motion_header(path, body)[:2]


def _motion_header(path: Path, body: str) -> tuple[int, float, int]:
    """Frames, frame time and the offset where the frame values start, checked to be sensible."""
    frames_match = re.search(r"Frames:\s*(\d+)", body)
    time_match = re.search(r"Frame Time:\s*([-+0-9.eEinfINFaA]+)", body)
    if not frames_match or not time_match:
        raise InputError(path, "MOTION section lacks 'Frames:' or 'Frame Time:'")
    frames = int(frames_match.group(1))
    try:
        frame_time = float(time_match.group(1))
    except ValueError as exc:
        raise InputError(path, f"Frame Time {time_match.group(1)!r} is not a number") from exc
    if not (math.isfinite(frame_time) and frame_time > 0):
        raise InputError(path, f"Frame Time must be a positive number of seconds, got {time_match.group(1)}")
    if frames == 0:
        raise InputError(path, "MOTION has 0 frames")
    if (frames - 1) * frame_time > MAX_CLIP_SECONDS:
        raise InputError(
            path, f"{frames} frames of {frame_time:g} s last beyond the {MAX_CLIP_SECONDS:g} s limit on a clip"
        )
    return frames, frame_time, time_match.end()


def _parse_hierarchy(path: Path, head: str) -> tuple[list[str], list[int], list[list[float]], list[list[str]]]:
    tokens = head.split()
    names: list[str] = []
    parents: list[int] = []
    offsets: list[list[float]] = []
    channels: list[list[str]] = []
    stack: list[int] = []  # open joints; -2 marks an End Site block
    pending: int | None = None
    i = 1
    try:
        while i < len(tokens):
            tok = tokens[i]
            if tok in ("ROOT", "JOINT"):
                if tok == "ROOT" and stack:
                    raise InputError(path, "ROOT inside another joint")
                if stack and stack[-1] < 0:
                    raise InputError(path, f"{tok} inside an End Site")
                names.append(tokens[i + 1])
                parents.append(stack[-1] if stack else -1)
                offsets.append([0.0, 0.0, 0.0])
                channels.append([])
                pending = len(names) - 1
                i += 2
            elif tok == "End":
                pending = -2
                i += 2
            elif tok == "{":
                if pending is None:
                    raise InputError(path, "'{' without a joint")
                stack.append(pending)
                pending = None
                i += 1
            elif tok == "}":
                if not stack:
                    raise InputError(path, "unbalanced '}' in HIERARCHY")
                stack.pop()
                i += 1
            elif tok == "OFFSET":
                try:
                    offset = [float(t) for t in tokens[i + 1 : i + 4]]
                except ValueError:
                    offset = []
                if len(offset) != 3:
                    raise InputError(path, f"OFFSET after token {i} must be three numbers")
                if stack and stack[-1] >= 0:
                    offsets[stack[-1]] = offset
                i += 4
            elif tok == "CHANNELS":
                if not stack or stack[-1] < 0:
                    raise InputError(path, "CHANNELS outside a joint (in an End Site or before ROOT)")
                if not tokens[i + 1].isdigit():
                    raise InputError(
                        path, f"CHANNELS of joint {names[stack[-1]]!r} needs a count, got {tokens[i + 1]!r}"
                    )
                count = int(tokens[i + 1])
                names_ = tokens[i + 2 : i + 2 + count]
                unknown = [n for n in names_ if n not in POSITION_CHANNELS and n not in ROTATION_CHANNELS]
                if unknown or len(names_) != count:
                    raise InputError(path, f"bad CHANNELS for joint {names[stack[-1]]!r}: {' '.join(names_) or 'none'}")
                channels[stack[-1]] = names_
                i += 2 + count
            else:
                raise InputError(path, f"unexpected token {tok!r} in HIERARCHY")
    except IndexError as exc:  # a keyword without the tokens it needs
        raise InputError(path, "HIERARCHY ends in the middle of a joint definition (truncated?)") from exc
    if stack:
        raise InputError(path, "HIERARCHY ends inside a joint (truncated?)")
    if not names:
        raise InputError(path, "HIERARCHY has no joints")
    if parents.count(-1) != 1:
        raise InputError(path, f"{parents.count(-1)} ROOT joints (need exactly one)")
    return names, parents, offsets, channels


def _parse_motion(path: Path, body: str, n_channels: int, max_frames: int | None) -> tuple[int, float, np.ndarray]:
    frames, frame_time, start = _motion_header(path, body)
    guard_allocation(str(path), frames, max(n_channels, 1) * 8, "frame")
    if n_channels == 0:
        raise InputError(path, "no CHANNELS in HIERARCHY")
    # parsed in C (a token list would cost ~60 bytes a value); numpy signals a token that is no number
    # with a warning (a ValueError in later versions): both mean the same here
    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecationWarning)
        try:
            text = body[start:]
            # numpy parses text of only whitespace as [-1.0]: no values is no values
            values = np.fromstring(text, dtype=np.float64, sep=" ") if text.strip() else np.zeros(0)
        except (ValueError, DeprecationWarning) as exc:
            raise InputError(path, "MOTION data holds a value that is not a number") from exc
    if values.size < frames * n_channels:
        raise InputError(
            path,
            f"MOTION data holds {values.size} values; {frames} frames x {n_channels} channels need "
            f"{frames * n_channels} (truncated?)",
        )
    values = values[: frames * n_channels].reshape(frames, n_channels)
    bad = ~(np.abs(values) <= MAX_ABS_VALUE)
    if bad.any():
        frame, column = np.argwhere(bad)[0]
        raise InputError(path, f"channel {column} of frame {frame} is non-finite or absurd ({values[frame, column]:g})")
    if max_frames is not None:
        values = values[:max_frames]
    return frames, frame_time, values
