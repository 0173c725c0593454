"""skelgen4d: animated meshes to skeleton motion, and text-driven skeletal animation.

The code lives in the top-level folders ``data_schemas/``, ``models/``, ``tasks/`` and ``flows/``,
installed as the subpackages ``skelgen4d.data_schemas`` and so on.
"""

__version__ = "0.1.0"
