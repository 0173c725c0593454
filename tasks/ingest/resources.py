"""Confined reading: a model's files are regular files, and what a model references stays in its folder.

Every reader opens its input through :func:`read_regular_file`, and a file that a model names (a glTF
buffer or image URI, the rest mesh next to a PC2 cache) through :func:`read_referenced_file`:

- the reference is percent-decoded, must be relative (no scheme, no absolute path, no drive, no NUL)
  and, after every symlink is resolved, must lie inside the folder that holds the model;
- the target must be a regular file: FIFOs, devices, sockets and folders are refused (opened without
  blocking, checked on the open descriptor, so a swapped-in FIFO cannot block either);
- no more than a stated number of bytes is read (a glTF buffer's ``byteLength``), so ``/dev/zero``-like
  sizes never reach memory.

Every refusal is an :class:`InputError` naming the model and the reference.
"""

from __future__ import annotations

import base64
import binascii
import os
import re
import stat
from pathlib import Path
from urllib.parse import unquote

from ...data_schemas.errors import InputError
from . import base

_SCHEME = re.compile(r"^[A-Za-z][A-Za-z0-9+.\-]*:")
_DRIVE = re.compile(r"^[A-Za-z]:[\\/]")


def read_regular_file(path: str | os.PathLike[str], max_bytes: int | None = None, what: str = "file") -> bytes:
    """The bytes of ``path``, which must be a regular file of at most ``max_bytes`` bytes.

    Parameters
    ----------
    path : the file (symlinks are followed: the caller named it)
    max_bytes : refuse a larger file without reading it (default ``base.MAX_DECODED_BYTES``)
    what : how errors name the file's role

    Returns
    -------
    bytes : the whole file
    """
    path = Path(path)
    return _read_open(path, path, base.MAX_DECODED_BYTES if max_bytes is None else max_bytes, what, exact=False)


def regular_file_size(path: str | os.PathLike[str], what: str = "file") -> int:
    """Size in bytes of ``path`` after checking, on a descriptor opened without blocking, that it is a regular file."""
    path = Path(path)
    fd = _open_regular(path, path, what)
    try:
        return os.fstat(fd).st_size
    finally:
        os.close(fd)


def read_referenced_file(model: str | os.PathLike[str], uri: str, length: int | None, what: str) -> bytes:
    """Read the file a model references by ``uri``, confined to the model's folder.

    Parameters
    ----------
    model : the referencing file; its folder is the only place a reference may lead
    uri : the reference as written in the model (percent-encoded, relative)
    length : read exactly this many bytes from the start (the file must hold them); ``None`` reads the
        whole file, at most ``MAX_DECODED_BYTES``
    what : the reference's role, for errors (``buffers[0]``)

    Returns
    -------
    bytes : ``length`` bytes (or the whole file)
    """
    model = Path(model)
    target = resolve_reference(model, uri, what)
    limit = base.MAX_DECODED_BYTES
    if length is None:
        return _read_open(model, target, limit, f"{what} file {uri!r}", exact=False)
    if length < 0 or length > limit:
        raise InputError(model, f"{what} declares {length} bytes, beyond the {limit >> 20} MiB limit")
    return _read_open(model, target, length, f"{what} file {uri!r}", exact=True)


def resolve_reference(model: str | os.PathLike[str], uri: str, what: str, missing_ok: bool = False) -> Path | None:
    """The real path a model's relative ``uri`` names, checked to lie inside the model's folder.

    Returns
    -------
    Path : symlink-free absolute path of an existing entry inside ``model``'s folder; None when it
    does not exist and ``missing_ok``
    """
    model = Path(model)
    if not isinstance(uri, str):
        raise InputError(model, f"{what} uri must be a string, got {type(uri).__name__}")
    relative = unquote(uri)
    if "\0" in relative:
        raise InputError(model, f"{what} uri {uri!r} holds a NUL character")
    if _SCHEME.match(relative) and not _DRIVE.match(relative):
        raise InputError(model, f"{what} uri {uri!r} is not a file in the model's folder (only relative paths)")
    if relative.startswith(("/", "\\")) or _DRIVE.match(relative) or os.path.isabs(relative):
        raise InputError(model, f"{what} uri {uri!r} is an absolute path; only files in the model's folder are read")
    folder = model.resolve().parent
    try:
        target = (folder / relative).resolve(strict=True)
    except FileNotFoundError as exc:
        if missing_ok:
            return None
        raise InputError(model, f"{what} file {uri!r} does not exist next to the model") from exc
    except (OSError, RuntimeError) as exc:  # a symlink loop, a name too long
        raise InputError(model, f"{what} file {uri!r} cannot be resolved ({exc.__class__.__name__})") from exc
    if not target.is_relative_to(folder):
        raise InputError(model, f"{what} uri {uri!r} leads outside the model's folder (to {target})")
    return target


def _open_regular(model: Path, target: Path, what: str) -> int:
    """A descriptor of ``target``, opened without blocking and checked to be a regular file."""
    flags = os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0)
    try:
        fd = os.open(target, flags)
    except FileNotFoundError as exc:
        raise InputError(model, f"{what} does not exist") from exc
    except OSError as exc:
        raise InputError(model, f"{what} cannot be opened ({exc.strerror or exc.__class__.__name__})") from exc
    mode = os.fstat(fd).st_mode
    if not stat.S_ISREG(mode):
        os.close(fd)
        kind = "a folder" if stat.S_ISDIR(mode) else "a FIFO" if stat.S_ISFIFO(mode) else "a device or socket"
        raise InputError(model, f"{what} is {kind}, not a regular file")
    return fd


def _read_open(model: Path, target: Path, limit: int, what: str, exact: bool) -> bytes:
    """Read ``limit`` bytes (``exact``) or the whole file (at most ``limit``) of a regular ``target``."""
    fd = _open_regular(model, target, what)
    try:
        info = os.fstat(fd)
        if exact and info.st_size < limit:
            raise InputError(model, f"{what} holds {info.st_size} bytes, fewer than the {limit} declared")
        if not exact and info.st_size > limit:
            raise InputError(model, f"{what} is {info.st_size} bytes, beyond the {limit >> 20} MiB limit")
        chunks, remaining, unread = [], limit, info.st_size
        while remaining > 0:  # bounded by ``limit`` whatever the file claims or grows to
            # ask for no more than the file holds (os.read allocates what is asked before reading)
            chunk = os.read(fd, min(remaining, max(unread, 0) + 1, 1 << 24))
            unread -= len(chunk)
            if not chunk:
                break
            chunks.append(chunk)
            remaining -= len(chunk)
        data = b"".join(chunks)
    except OSError as exc:
        raise InputError(model, f"{what} cannot be read ({exc.strerror or exc.__class__.__name__})") from exc
    finally:
        os.close(fd)
    if exact and len(data) < limit:
        raise InputError(model, f"{what} holds {len(data)} bytes, fewer than the {limit} declared")
    return data


def decode_data_uri(model: str | os.PathLike[str], uri: str, length: int | None, what: str) -> tuple[bytes, str]:
    """Decode a base64 ``data:`` URI, refusing one whose payload would exceed ``length`` (or the guard).

    Returns
    -------
    payload : the decoded bytes (``length`` of them when given, from the start)
    mime : the media type (``""`` when the URI names none)
    """
    header, sep, payload = uri.partition(",")
    if not sep or not header.startswith("data:"):
        raise InputError(model, f"{what} has a malformed data URI (no ',' after the media type)")
    mime = header[5:].split(";")[0]
    if not header.endswith(";base64"):
        raise InputError(model, f"{what} data URI is not base64-encoded")
    limit = base.MAX_DECODED_BYTES if length is None else length
    if len(payload) * 3 // 4 > limit + 3 and length is None:
        raise InputError(model, f"{what} data URI holds more than {limit >> 20} MiB")
    try:
        # only what is needed is decoded: a URI that claims more than its byteLength is cut first
        cut = payload if length is None else payload[: -(-length // 3) * 4]
        data = base64.b64decode(cut, validate=False)
    except (binascii.Error, ValueError) as exc:
        raise InputError(model, f"{what} data URI is not valid base64") from exc
    if length is not None:
        if len(data) < length:
            raise InputError(model, f"{what} data URI holds {len(data)} bytes, byteLength says {length}")
        data = data[:length]
    return data, mime


def referenced_files(path: str | os.PathLike[str]) -> list[Path]:
    """Every file a model reads besides itself, resolved and confined (for cache keys and hashes).

    A ``.gltf``/``.glb``'s external buffers and images, an ``.fbx``'s PC2 vertex caches, a ``.pc2``'s
    rest mesh; nothing for other formats. Raises :class:`InputError` like the readers do.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix in (".gltf", ".glb"):
        from .gltf_document import external_references

        return external_references(path)
    if suffix == ".fbx":
        from .fbx_geometry import cache_files
        from .fbx_nodes import parse_fbx_nodes
        from .fbx_scene import FbxScene

        return cache_files(FbxScene(parse_fbx_nodes(path)[1], str(path)))
    if suffix == ".pc2":
        from .meshseq import find_rest_mesh

        rest = find_rest_mesh(path)
        return [] if rest is None else [rest]
    return []
