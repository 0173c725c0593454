"""The procedural zoo's manifest (what ``write_zoo`` wrote) and the Truebones prompt template.

Imports nothing from ``tasks`` or ``models``: the zoo writes these records and dataset discovery reads them.
"""

from __future__ import annotations

from pydantic import BaseModel, Field

ZOO_FORMAT_VERSION = 1


def truebones_prompt(category: str, action: str) -> str:
    """The paper's prompt template for Truebones Zoo (DESIGN.md section 1), also used for generic files.

    Parameters
    ----------
    category : the object class (a creature's category, or a file's stem)
    action : the action name (a clip or BVH file name)

    Returns
    -------
    "This model represents a <category> creature or object. This animation shows the <category>
    performing the action <action>."
    """
    return (
        f"This model represents a {category} creature or object. "
        f"This animation shows the {category} performing the action {action}."
    )


class ZooAction(BaseModel):
    """One action of a zoo creature and the files that hold it (paths relative to the zoo folder)."""

    name: str
    frames: int
    fps: float
    prompt: str
    gltf: str
    bvh: str


class ZooCreature(BaseModel):
    """A creature's manifest entry. Joint positions are not copied here: the BVH (offsets and
    channels) and the GLB (joint nodes, animation) hold them exactly."""

    name: str
    kind: str
    category: str
    joints: int
    joint_names: list[str]
    vertices: int
    faces: int
    rest_glb: str
    actions: list[ZooAction]


class ZooManifest(BaseModel):
    """What :func:`write_zoo` wrote; ``files`` maps each relative path to its sha256."""

    format_version: int = ZOO_FORMAT_VERSION
    seed: int
    count: int
    vertices: int | None = None
    creatures: list[ZooCreature]
    files: dict[str, str]
    # Filled per run, not saved: which files this run (re)wrote and which it left as they were.
    written: list[str] = Field(default_factory=list, exclude=True)
    skipped: list[str] = Field(default_factory=list, exclude=True)
    removed: list[str] = Field(default_factory=list, exclude=True)


MANIFEST_NAME = "zoo_manifest.json"
