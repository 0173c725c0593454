"""Demo data: the procedural zoo to train on, and one creature held out of it to animate."""

from __future__ import annotations

import os
from pathlib import Path

from pydantic import BaseModel

from ..data_schemas.atomic import write_bytes_atomic
from .export.gltf_writer import build_skinned_glb
from .zoo import make_zoo, write_zoo


class DemoData(BaseModel):
    """Where the demo's inputs are: the zoo (training data) and the held-out mesh with its prompt."""

    zoo: str
    truebones: str
    held_out_mesh: str
    held_out_name: str
    prompt: str


def prepare_demo_data(
    out_dir: str | os.PathLike[str],
    creatures: int = 5,
    vertices: int = 1500,
    seed: int = 0,
    action: str = "walk",
    seconds: float | None = None,
) -> DemoData:
    """Write a ``creatures``-strong zoo under ``out_dir/zoo`` (clips continued to about ``seconds``
    with travel, turns and speed changes) and the rest mesh of the next zoo creature (which no
    training sequence shows) as ``out_dir/held_out/<Name>.glb``.

    The prompt follows the training prompts' template for the held-out creature and ``action``.
    Files that already hold the same bytes are kept, so a re-run writes nothing.
    """
    out = Path(out_dir)
    write_zoo(out / "zoo", seed=seed, count=creatures, vertices=vertices, seconds=seconds)
    held_out = make_zoo(seed=seed, count=creatures + 1, vertices=vertices)[-1]
    mesh = out / "held_out" / f"{held_out.name}.glb"
    data = build_skinned_glb(held_out.rig, held_out.faces, None, name=held_out.name)
    if not (mesh.is_file() and mesh.read_bytes() == data):
        write_bytes_atomic(mesh, data)
    return DemoData(
        zoo=str(out / "zoo"),
        truebones=str(out / "zoo" / "truebones"),
        held_out_mesh=str(mesh),
        held_out_name=held_out.name,
        prompt=held_out.prompt(action),
    )
