"""The child process that runs pymeshlab's decimation for :func:`.mesh.decimate`.

pymeshlab is not thread-safe (two decimations in worker threads segfault) and, once used from worker
threads, its static destructors corrupt the heap at interpreter exit (glibc aborts the caller with
exit 134 after its work is done). So it never runs in the caller's process: this script is started
with ``python -I`` (it imports nothing of this package), reads one ``.npz`` on stdin (``vertices``
(N, 3) float64, ``faces`` (F, 3) int32, ``target_faces`` int) and writes one on stdout (``vertices``
(M, 3) float64, ``faces`` (G, 3) int64, ``method``: ``quadric``, ``clustering`` or ``none`` when both
filters failed), then leaves with ``os._exit`` so that pymeshlab's destructors never run here either.
"""

from __future__ import annotations

import io
import os
import sys

import numpy as np


def decimate_with_meshlab(vertices: np.ndarray, faces: np.ndarray, target_faces: int) -> tuple[np.ndarray, ...]:
    """Quadric edge collapse to ``target_faces`` faces, vertex clustering when that fails.

    Parameters
    ----------
    vertices : (N, 3) float64; faces : (F, 3) int32; target_faces : the face budget

    Returns
    -------
    vertices (M, 3) float64, faces (G, 3) int64 and the method's name (``none``: input unchanged)
    """
    import pymeshlab  # only ever imported in this child process

    def run(apply) -> tuple[np.ndarray, np.ndarray] | None:
        ms = pymeshlab.MeshSet()
        ms.add_mesh(pymeshlab.Mesh(vertex_matrix=vertices, face_matrix=faces))
        try:
            apply(ms)
        except (pymeshlab.PyMeshLabException, RuntimeError, ValueError):  # e.g. non-manifold input
            return None
        m = ms.current_mesh()
        v, f = m.vertex_matrix().astype(np.float64), m.face_matrix().astype(np.int64)
        return (v, f) if len(f) and len(v) >= 4 else None

    out = run(
        lambda ms: ms.meshing_decimation_quadric_edge_collapse(
            targetfacenum=int(target_faces), preservenormal=True, qualitythr=0.3, autoclean=True
        )
    )
    if out is not None:
        return out[0], out[1], "quadric"
    cell = pymeshlab.PercentageValue(100.0 * np.sqrt(2.0 / max(target_faces, 1)))
    out = run(lambda ms: ms.meshing_decimation_clustering(threshold=cell))
    if out is not None:
        return out[0], out[1], "clustering"
    return vertices, faces.astype(np.int64), "none"


def main() -> None:
    """Read the request on stdin, write the decimated mesh on stdout, exit without destructors."""
    with np.load(io.BytesIO(sys.stdin.buffer.read()), allow_pickle=False) as request:
        vertices = np.ascontiguousarray(request["vertices"], dtype=np.float64)
        faces = np.ascontiguousarray(request["faces"], dtype=np.int32)
        target = int(request["target_faces"])
    v, f, method = decimate_with_meshlab(vertices, faces, target)
    reply = io.BytesIO()
    np.savez(reply, vertices=v, faces=f, method=np.array(method))
    sys.stdout.buffer.write(reply.getvalue())
    sys.stdout.flush()
    os._exit(0)


if __name__ == "__main__":
    main()
