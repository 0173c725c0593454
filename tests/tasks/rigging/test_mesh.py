"""Decimation runs pymeshlab in a child process: concurrent geometric rigs of big meshes from worker
threads leave the process healthy, and it exits 0 (in-process, two such decimations crashed 6 of 6
runs with SIGSEGV or glibc's heap-corruption abort)."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import numpy as np

from skelgen4d.tasks.rigging.mesh import decimate, make_work_mesh, weld
from skelgen4d.tasks.zoo import make_creature

THREADED_RIGS = textwrap.dedent(
    """
    import sys
    from concurrent.futures import ThreadPoolExecutor
    from skelgen4d.tasks.rigging import rig_mesh
    from skelgen4d.tasks.zoo import make_creature

    creatures = [make_creature(kind, seed=0, vertices=16000) for kind in ("quadruped", "biped")]
    with ThreadPoolExecutor(2) as pool:
        rigs = list(pool.map(lambda c: rig_mesh(c.rig.rest_vertices, c.faces, "geometric"), creatures))
    print(",".join(r.extra["decimation"] for r in rigs), "pymeshlab" in sys.modules)
    """
)


def test_threaded_big_rigs_exit_cleanly():
    for _ in range(3):
        done = subprocess.run([sys.executable, "-c", THREADED_RIGS], capture_output=True, text=True, timeout=600)
        assert done.returncode == 0, done.stderr[-2000:]
        assert done.stdout.split() == ["quadric,quadric", "False"]  # pymeshlab never loaded here


def test_decimate_in_child_process():
    creature = make_creature("quadruped", seed=0, vertices=6000)
    v, f, _ = weld(creature.rig.rest_vertices, creature.faces)
    v2, f2, how = decimate(v, f, 2000)
    assert how == "quadric" and 0 < len(f2) <= 2000 and v2.dtype == np.float64 and f2.dtype == np.int64
    assert f2.max() < len(v2)
    # Within budget: untouched, no child started.
    same = decimate(v, f, len(f))
    assert same[0] is v and same[2] == "none"
    work = make_work_mesh(creature.rig.rest_vertices, creature.faces, 2000)
    assert work.decimation == "quadric" and work.source_to_work is None and len(work.faces) <= 2000


def test_decimate_child_failure_keeps_the_mesh(monkeypatch, tmp_path):
    broken = tmp_path / "worker.py"
    broken.write_text("import os\nos.abort()\n")
    monkeypatch.setattr("skelgen4d.tasks.rigging.mesh.MESHLAB_WORKER", broken)
    creature = make_creature("fish", seed=0, vertices=3000)
    v, f, _ = weld(creature.rig.rest_vertices, creature.faces)
    v2, f2, how = decimate(v, f, 500)
    assert v2 is v and f2 is f and how.startswith("failed")
