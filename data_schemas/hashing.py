"""Content digests: the one place cache keys, config keys and file hashes are computed."""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, is_dataclass

from pydantic import BaseModel


def plain(obj: object) -> object:
    """Dataclasses and pydantic models (nested) -> JSON-able dicts, lists and scalars."""
    if is_dataclass(obj) and not isinstance(obj, type):
        return {k: plain(v) for k, v in asdict(obj).items()}
    if isinstance(obj, BaseModel):
        return plain(obj.model_dump())
    if isinstance(obj, dict):
        return {str(k): plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [plain(v) for v in obj]
    return obj


def digest(obj: object, length: int | None = 16) -> str:
    """A stable SHA-256 hex digest of a JSON-able value (keys sorted); ``length`` characters, or all 64."""
    text = hashlib.sha256(json.dumps(plain(obj), sort_keys=True, default=str).encode()).hexdigest()
    return text if length is None else text[:length]
