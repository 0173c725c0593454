"""skelgen4d: animated meshes to skeleton motion, and text-driven skeletal animation.

The code lives in the top-level folders ``data_schemas/``, ``models/``, ``tasks/`` and ``flows/``,
installed as the subpackages ``skelgen4d.data_schemas`` and so on.
"""

import os

__version__ = "0.1.0"

# Prefect offline hygiene, before anything imports prefect: no telemetry, and a longer start-up
# timeout for the ephemeral server (the default 20 s was exceeded here on a fresh database).
os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
os.environ.setdefault("DO_NOT_TRACK", "1")
os.environ.setdefault("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "120")
