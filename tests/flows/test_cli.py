"""The CLI's promise when a command cannot run: exit 2, one clear line, and with ``--json`` one JSON
object on stdout, never a traceback (through the real entry point, ``python -m skelgen4d``)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path


def skelgen4d(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "skelgen4d", *args], capture_output=True, text=True, timeout=300, check=False
    )


def assert_one_clear_error(out: subprocess.CompletedProcess, *words: str) -> dict:
    assert out.returncode == 2, out.stderr[-2000:]
    payload = json.loads(out.stdout)
    assert set(payload) == {"error"}
    assert all(word in payload["error"] for word in words), payload
    assert "Traceback" not in out.stderr, out.stderr[-3000:]
    assert f"error: {payload['error']}" in out.stderr
    return payload


def test_a_data_root_holding_a_file_where_a_folder_goes(tmp_path, shared_file):
    root = tmp_path / "root"
    root.mkdir()
    (root / "records").write_text("not a folder")
    out = skelgen4d(
        "dataset", "run", "--source", str(shared_file("real/Flamingo.glb")), "--data-root", str(root), "--json"
    )
    assert_one_clear_error(out, str(root / "records"), "folder")


def test_a_data_root_that_cannot_be_created(tmp_path, shared_file):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    root = blocker / "root"  # under a regular file: no folder can be made there
    out = skelgen4d(
        "dataset", "run", "--source", str(shared_file("real/Flamingo.glb")), "--data-root", str(root), "--json"
    )
    assert_one_clear_error(out, str(root), "cannot write the data root")
    assert not Path(root).exists()


def test_export_of_an_unknown_sequence(tmp_path):
    root = tmp_path / "root"
    root.mkdir()
    out = skelgen4d("export", "nothing-here", "--data-root", str(root), "--glb", str(tmp_path / "x.glb"), "--json")
    assert_one_clear_error(out, "nothing-here")
    assert not (tmp_path / "x.glb").exists()


def test_training_on_a_damaged_shard_is_one_error_in_words(tmp_path):
    """A flow that fails on bad input: Prefect's tracebacks are dropped, the error is said once."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from skelgen4d.data_schemas.shards import SHARD_SCHEMA
    from skelgen4d.tasks import training

    good = tmp_path / "good"
    training.write_zoo_shards(good, seed=0, count=2, vertices=300)
    rows = pq.read_table(good / "part-00000.parquet").to_pylist()
    rows[0]["poses"][0][0][0] = float("nan")
    root = tmp_path / "root"
    (root / "shards").mkdir(parents=True)
    pq.write_table(pa.Table.from_pylist(rows, schema=SHARD_SCHEMA), root / "shards" / "part-00000.parquet")
    out = skelgen4d("train", "--data-root", str(root), "--out", str(tmp_path / "ckpt"), "--steps", "2", "--json")
    assert_one_clear_error(out, "part-00000.parquet", "non-finite")
    assert not list((tmp_path / "ckpt").rglob("*.pt"))


def test_eval_report_into_a_locked_data_root_is_refused(tmp_path):
    """`eval report` writes <root>/reports, so it takes the root's lock like every writer."""
    from skelgen4d.data_schemas.dataroot import data_root_lock

    root, checkpoints = tmp_path / "root", tmp_path / "ckpt"
    checkpoints.mkdir()
    with data_root_lock(root, command="dataset run"):
        out = skelgen4d("eval", "report", "--data-root", str(root), "--checkpoints", str(checkpoints), "--json")
    assert_one_clear_error(out, str(root), "lock")
    assert not (root / "reports").exists()


# What a command may not import: Prefect and torch take seconds to load, and ingest, rig and fit
# (the fast solver) need neither; the command line itself needs only Click.
NEVER_FOR_STAGE1 = ("torch", "prefect", "pymeshlab", "trimesh", "matplotlib", "pyarrow")
NOT_FOR_THE_COMMAND_LINE = NEVER_FOR_STAGE1 + ("numpy", "scipy", "numba", "pyarrow", "pydantic")


def modules_after(code: str, tmp_path: Path) -> set[str]:
    """The top-level packages loaded once ``code`` has run in a fresh interpreter."""
    listing = tmp_path / "modules.json"
    script = f"{code}\nimport json, sys\nopen({str(listing)!r}, 'w').write(json.dumps(sorted(sys.modules)))\n"
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300, check=False)
    assert out.returncode == 0, out.stderr[-2000:]
    return {name.split(".")[0] for name in json.loads(listing.read_text())}


def test_the_command_line_loads_only_click(tmp_path):
    """``skelgen4d --help`` and every command's parsing: each command imports what it needs when it runs."""
    loaded = modules_after("import skelgen4d.flows.cli", tmp_path)
    assert "click" in loaded
    assert not loaded & set(NOT_FOR_THE_COMMAND_LINE), sorted(loaded & set(NOT_FOR_THE_COMMAND_LINE))


def test_ingest_rig_and_fit_load_neither_prefect_nor_torch(tmp_path, shared_file):
    fox = str(shared_file("gltf/Fox.glb"))
    for args in (
        ["ingest", fox, "--out", str(tmp_path / "root"), "--json"],
        ["rig", fox, "--method", "source", "--out", str(tmp_path / "rig.npz"), "--json"],
        ["fit", fox, "--rig", "source", "--json"],
    ):
        loaded = modules_after(f"from skelgen4d.flows.cli import main\nmain({args!r}, standalone_mode=False)", tmp_path)
        assert not loaded & set(NEVER_FOR_STAGE1), (args[0], sorted(loaded & set(NEVER_FOR_STAGE1)))
    assert (tmp_path / "rig.npz").exists() and list((tmp_path / "root" / "sequences").glob("Fox__*.npz"))


def test_bench_dataset_over_real_files_reports_both_vertex_counts(shared_file):
    """The bounded-fit figure over a real file: every window timed, per 1,000 of the file's vertices
    and per 1,000 distinct positions (the Flamingo's glTF splits 64 of its vertices at seams)."""
    out = skelgen4d("bench", "dataset", str(shared_file("real/Flamingo.glb")), "--repeat", "2", "--json")
    assert out.returncode == 0, out.stderr[-2000:]
    figures = json.loads(out.stdout)
    assert figures["sequences"] == len(figures["per_sequence"]) == 2 and figures["config"]["repeat"] == 2
    for row in figures["per_sequence"]:
        assert row["distinct_vertices"] == 273 < row["vertices"] == 337
        assert row["seconds"] + 0.002 >= row["rig_seconds"] + row["fit_seconds"] > 0  # each rounded to 1 ms
        assert row["seconds_per_1k_distinct_vertices"] > row["seconds_per_1k_vertices"] > 0
    assert figures["slowest_vs_median"] >= 1 and figures["slowest_vs_median_distinct"] >= 1
