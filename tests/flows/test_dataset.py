"""The dataset flow on a real (ephemeral) Prefect: shards, caching, failures, re-runs, locking, kills."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import duckdb
import numpy as np
import pyarrow.parquet as pq
import pytest

from skelgen4d.data_schemas.errors import InputError
from skelgen4d.data_schemas.shards import SHARD_SCHEMA, row_arrays
from skelgen4d.tasks import dataset
from skelgen4d.tasks.dataset import process
from skelgen4d.tasks.ingest.sources import SourceItem
from skelgen4d.tasks.zoo import write_zoo


@pytest.fixture(scope="module")
def prefect_server(prefect_api):
    with prefect_api():
        yield


@pytest.fixture(scope="module")
def zoo_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("zoo")
    write_zoo(root, seed=0, count=2, vertices=400)
    return root


def _run(**kwargs):
    from skelgen4d.flows.dataset import DatasetRunParams, run_dataset

    return run_dataset(DatasetRunParams(**{"frames": 12, "windows": "first", "workers": 2, "rig": "source"} | kwargs))


def _shard_ids(data_root: Path) -> list[str]:
    ids = []
    for shard in dataset.current_shards(data_root):
        ids += pq.read_table(shard, columns=["id"]).column("id").to_pylist()
    return ids


def _no_partial_files(root: Path) -> None:
    leftovers = [p for p in root.rglob(".*") if p.is_file() and p.name != ".lock"]
    assert not leftovers, leftovers


def test_zoo_run_shards_cache_and_refit(prefect_server, zoo_dir, tmp_path):
    data = tmp_path / "data"
    first = _run(source=str(zoo_dir), data_root=str(data))
    n_gltf = len(list((zoo_dir / "gltf").glob("*.glb")))
    n_tb = len(list((zoo_dir / "truebones").glob("*/*.bvh")))
    assert first.total == n_gltf + n_tb and first.succeeded == first.total, json.loads(Path(first.report).read_text())[
        "failure_reasons"
    ]
    ids = _shard_ids(data)
    assert len(ids) == len(set(ids)) == first.total
    table = pq.read_table(first.shards[0])
    assert table.schema.equals(SHARD_SCHEMA, check_metadata=False)
    row = table.slice(0, 1).to_pylist()[0]
    arrays = row_arrays(row)
    assert arrays["poses"].shape == (12, row["joints"], 6) and row["success"] and row["mse"] < 1e-10
    # Readable without our code: DuckDB over the shard files.
    con = duckdb.connect()
    count, max_mse = con.execute(
        f"select count(*), max(mse) from read_parquet('{data / 'shards'}/*.parquet')"
    ).fetchone()
    assert count == first.total and max_mse < 1e-10
    manifest = pq.read_table(first.manifest).to_pylist()
    assert len(manifest) == 3 * first.total and {r["stage"] for r in manifest} == {"ingest", "rig", "fit"}
    report = json.loads(Path(first.report).read_text())
    assert report["overall"]["success_rate"] == 1.0 and set(report["per_dataset"]) == {"zoo", "truebones"}
    # A zoo's GLBs are grouped by creature (from the zoo manifest), like its Truebones part.
    assert {"zoo/Dog", "zoo/Human", "truebones/Dog", "truebones/Human"} <= set(report["per_category"])
    assert (data / "reports" / "report.md").read_text().startswith("# Dataset run")

    # Unchanged data: every stage served from earlier work, same shard content.
    second = _run(source=str(zoo_dir), data_root=str(data))
    assert second.succeeded == first.total and sorted(_shard_ids(data)) == sorted(ids)
    assert second.shards == first.shards  # the same fit rows: the shard files are kept, not rewritten
    records = dataset.load_outcomes(data)
    assert all(all(s.cached for s in r.stages.values()) for r in records.values())

    # Only the fit config changed: re-fit without re-ingesting or re-rigging.
    third = _run(source=str(zoo_dir), data_root=str(data), solver="lstsq")
    assert third.total == first.total
    records = dataset.load_outcomes(data)
    assert all(
        r.stages["ingest"].cached and r.stages["rig"].cached and not r.stages["fit"].cached for r in records.values()
    )
    assert {
        pq.read_table(s, columns=["solver"]).column("solver").to_pylist()[0] for s in dataset.current_shards(data)
    } == {"lstsq"}
    _no_partial_files(data)


def _broken_folder(zoo_dir: Path, tmp_path: Path) -> Path:
    folder = tmp_path / "mixed"
    folder.mkdir()
    good = sorted((zoo_dir / "gltf").glob("*.glb"))[:3]
    for g in good:
        shutil.copy(g, folder / g.name)
    data = good[0].read_bytes()
    (folder / "truncated.glb").write_bytes(data[: len(data) // 3])
    (folder / "garbage.glb").write_bytes(os.urandom(2000))
    (folder / "empty.gltf").write_bytes(b"")
    nan = folder / "nan.npy"
    arr = np.random.default_rng(0).normal(size=(4, 10, 3))
    arr[2, 3, 1] = np.nan
    np.save(nan, arr)
    return folder


def test_broken_files_then_only_failed(prefect_server, zoo_dir, tmp_path, shared_file):
    folder = _broken_folder(zoo_dir, tmp_path)
    # A real file whose own rig fails validity (840 joints under 88 roots).
    shutil.copy(shared_file("gltf/RecursiveSkeletons.glb"), folder / "RecursiveSkeletons.glb")
    data = tmp_path / "data"
    summary = _run(source=str(folder), data_root=str(data))
    assert summary.total == 8 and summary.succeeded == 3 and summary.failed == 5
    assert sorted(_shard_ids(data)) == sorted(p.stem for p in sorted((zoo_dir / "gltf").glob("*.glb"))[:3])
    report = json.loads(Path(summary.report).read_text())
    reasons = " ".join(report["failure_reasons"])
    assert "truncated" in reasons and "non-finite" in reasons and "empty file" in reasons
    records = dataset.load_outcomes(data)
    assert records["truncated"].failed_stage == "ingest" and "truncated.glb" in records["truncated"].reason
    bad_rig = records["RecursiveSkeletons"]
    assert bad_rig.failed_stage == "rig" and not bad_rig.rig_valid and "too_many_joints" in bad_rig.rig_problems
    assert any(r.startswith("rig: invalid rig") for r in report["failure_reasons"])
    assert bad_rig.fit_row is None  # criterion i failed: no fit was spent on it

    # Repair one file; --only-failed re-processes exactly the four failed sequences.
    shutil.copy(sorted((zoo_dir / "gltf").glob("*.glb"))[3], folder / "truncated.glb")
    again = _run(source=str(folder), data_root=str(data), only_failed=True)
    assert again.total == 5 and again.succeeded == 1
    ids = _shard_ids(data)
    assert len(ids) == len(set(ids)) == 4 and "truncated" in ids
    _no_partial_files(data)


def _flaky_ingest(monkeypatch, failing: str, times: int) -> dict:
    """Make ingest raise a transient OSError for the source named ``failing``, ``times`` times."""
    calls: dict[str, int] = {}
    real = process.ingest_item

    def ingest(item, *args, **kwargs):
        name = Path(item.source).name
        calls[name] = calls.get(name, 0) + 1
        if name == failing and calls[name] <= times:
            raise OSError(f"simulated transient read error #{calls[name]}")
        return real(item, *args, **kwargs)

    monkeypatch.setattr(process, "ingest_item", ingest)
    return calls


def _three_good_files(zoo_dir: Path, tmp_path: Path) -> tuple[Path, list[Path]]:
    folder = tmp_path / "mixed"
    folder.mkdir()
    good = sorted((zoo_dir / "gltf").glob("*.glb"))[:3]
    for glb in good:
        shutil.copy(glb, folder / glb.name)
    return folder, good


def test_transient_errors_retry_bad_input_does_not(prefect_server, zoo_dir, tmp_path, monkeypatch):
    folder, good = _three_good_files(zoo_dir, tmp_path)
    (folder / "garbage.glb").write_bytes(b"not a glb at all" * 8)
    calls = _flaky_ingest(monkeypatch, good[0].name, times=1)
    summary = _run(source=str(folder), data_root=str(tmp_path / "data"), batch_size=1)
    assert summary.total == 4 and summary.succeeded == 3
    records = dataset.load_outcomes(tmp_path / "data")
    assert (
        records[good[0].stem].status == "succeeded" and records[good[0].stem].attempts == 2 and calls[good[0].name] == 2
    )
    assert (
        records["garbage"].failed_stage == "ingest" and records["garbage"].attempts == 1 and calls["garbage.glb"] == 1
    )


def test_a_persistent_error_fails_only_its_sequence(prefect_server, zoo_dir, tmp_path, monkeypatch):
    folder, good = _three_good_files(zoo_dir, tmp_path)
    _flaky_ingest(monkeypatch, good[1].name, times=10**6)
    data = tmp_path / "data"
    summary = _run(source=str(folder), data_root=str(data), batch_size=3)  # all three in one task
    assert summary.total == 3 and summary.succeeded == 2 and summary.failed == 1
    records = dataset.load_outcomes(data)
    crashed = records[good[1].stem]
    assert (
        crashed.failed_stage == "crash"
        and "simulated transient read error" in crashed.reason
        and good[1].name in crashed.reason
    )
    assert sorted(_shard_ids(data)) == sorted([good[0].stem, good[2].stem])
    report = json.loads(Path(summary.report).read_text())
    assert report["overall"]["succeeded"] == 2 and any(r.startswith("crash:") for r in report["failure_reasons"])


def test_a_full_disk_is_one_clear_error(prefect_server, zoo_dir, tmp_path, monkeypatch):
    """ENOSPC while writing completion records (inside the tasks and in the flow): one InputError
    naming the data root, no traceback, nothing partial left."""
    import errno

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    folder, _ = _three_good_files(zoo_dir, tmp_path)
    monkeypatch.setattr(process, "write_outcome", full)
    data = tmp_path / "data"
    with pytest.raises(InputError, match="cannot write the data root") as caught:
        _run(source=str(folder), data_root=str(data), batch_size=3)
    assert str(data) in str(caught.value) and "No space left" in str(caught.value)
    _no_partial_files(data)


def test_batches_balance_workers_and_cap_their_size():
    items = [SourceItem(source=f"/x/{i}.glb", kind="gltf") for i in range(1000)]
    batches = dataset.plan_batches(items, workers=2)
    assert [i for b in batches for i in b] == items and max(map(len, batches)) == dataset.MAX_BATCH
    assert len(dataset.plan_batches(items[:24], workers=2)) == 12 and dataset.plan_batches([], 2) == []
    assert [len(b) for b in dataset.plan_batches(items[:5], workers=2, batch_size=2)] == [2, 2, 1]


def test_second_run_on_a_locked_root_refuses(tmp_path):
    with (
        dataset.data_root_lock(tmp_path),
        pytest.raises(InputError, match="another run holds the lock"),
        dataset.data_root_lock(tmp_path),
    ):
        pass


def _cli_env(prefect_home: Path) -> dict:
    env = dict(os.environ)
    env.pop("PREFECT_API_URL", None)
    env.update(
        {
            "PREFECT_HOME": str(prefect_home),
            "PREFECT_SERVER_ANALYTICS_ENABLED": "false",
            "DO_NOT_TRACK": "1",
            "PYTHONUNBUFFERED": "1",
        }
    )
    return env


def test_sigkill_twice_then_rerun_leaves_complete_shards(zoo_dir, tmp_path, prefect_home):
    """A run killed while sequences are being written, the next one killed once shard files start to
    appear, then a third: after each kill the listed shards are complete and nothing partial is
    visible, and the third run finishes the dataset."""
    data = tmp_path / "data"
    cmd = [sys.executable, "-m", "skelgen4d", "dataset", "run", "--source", str(zoo_dir), "--data-root", str(data)]
    cmd += ["--frames", "12", "--rig", "source", "--windows", "first", "--json"]
    for kill_at in ("mid-sequences", "shards"):
        proc = subprocess.Popen(
            cmd, env=_cli_env(prefect_home), stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, start_new_session=True
        )
        deadline = time.time() + 300
        while proc.poll() is None and time.time() < deadline:
            if kill_at == "mid-sequences" and len(list((data / "records").glob("*.json"))) >= 3:
                break
            if kill_at == "shards" and any((data / "shards").glob("*")):
                break
            time.sleep(0.02)
        killed = proc.poll() is None
        if killed:
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
        assert killed, f"the run finished before the kill point ({kill_at})"
        for shard in dataset.current_shards(data):  # what a reader lists is complete
            pq.read_table(shard)
    rerun = subprocess.run(cmd, env=_cli_env(prefect_home), capture_output=True, text=True, timeout=600)
    assert rerun.returncode == 0, rerun.stderr[-2000:]
    summary = json.loads(rerun.stdout)
    ids = _shard_ids(data)
    assert summary["succeeded"] == summary["total"] and len(ids) == len(set(ids)) == summary["total"]
    assert {p.name for p in (data / "shards").glob("*.parquet")} == {Path(s).name for s in summary["shards"]}
    manifest = pq.read_table(data / "manifest.parquet").to_pylist()
    assert len(manifest) == 3 * summary["total"] and all(r["status"] == "succeeded" for r in manifest)
    _no_partial_files(data)


def _cli_run(prefect_home: Path, source: Path, data: Path, *options: str) -> dict:
    cmd = [sys.executable, "-m", "skelgen4d", "dataset", "run", "--source", str(source), "--data-root", str(data)]
    result = subprocess.run(
        cmd + list(options) + ["--json"], env=_cli_env(prefect_home), capture_output=True, text=True, timeout=600
    )
    assert result.returncode == 0, result.stderr[-3000:]
    return json.loads(result.stdout)


def _every_entry_accounted_for(source: Path, summary: dict, data: Path) -> None:
    """Every file under ``source`` is a sequence's source (or inside a frame folder) or listed as skipped."""
    sources = {o.source for o in dataset.load_outcomes(data).values()}
    skipped = {s["path"] for s in summary["skipped"]}
    assert all(s["reason"] for s in summary["skipped"])
    for path in source.rglob("*"):
        if path.is_file():
            assert str(path) in sources | skipped or str(path.parent) in sources, path


def _glb_clips_fitted(data: Path) -> None:
    """Every clip of every GLB has a fitted row, or is flagged static."""
    from skelgen4d.tasks.ingest.clips import list_clips

    records = dataset.load_outcomes(data)
    rows = {r["id"]: r for shard in dataset.current_shards(data) for r in pq.read_table(shard).to_pylist()}
    glbs = {o.source for o in records.values() if o.source.endswith(".glb")}
    for glb in glbs:
        mine = [o for o in records.values() if o.source == glb]
        assert len(mine) == len(list_clips(glb)), glb
        for outcome in mine:
            assert outcome.status == "static" or (outcome.id in rows and rows[outcome.id]["kind"] == "fitted"), (
                outcome.id,
                outcome.reason,
            )
            if outcome.id in rows:
                row = rows[outcome.id]
                assert row["success"] == outcome.success and row["mse"] == pytest.approx(outcome.mse)


def test_flat_mixed_folder_of_real_files_with_the_default_rig(shared_data, tmp_path, prefect_home):
    """GLBs and a BVH side by side, with the default geometric rig: exit 0, every GLB clip fitted,
    the BVH a skeleton-only row, the README skipped with its reason; a row equals what fit prints."""
    folder = tmp_path / "downloads"
    folder.mkdir()
    for glb in sorted((shared_data / "real").glob("*.glb")) + [shared_data / "gltf" / "Fox.glb"]:
        (folder / glb.name).symlink_to(glb)
    (folder / "01_01.bvh").symlink_to(shared_data / "bvh" / "cmu" / "01_01.bvh")
    (folder / "README.md").write_text("downloaded from the web")
    data = tmp_path / "data"
    summary = _cli_run(prefect_home, folder, data, "--kind", "generic", "--frames", "4", "--windows", "first")
    assert summary["skeleton_motion"] == 1 and summary["skipped"] == [
        {"path": str(folder / "README.md"), "reason": "not an animation format (.md)"}
    ]
    _every_entry_accounted_for(folder, summary, data)
    _glb_clips_fitted(data)
    report = json.loads(Path(summary["report"]).read_text())
    assert report["frames"]["frames_used"] == summary["frames_used"] > 0
    fitted = subprocess.run(
        [sys.executable, "-m", "skelgen4d", "fit", str(folder / "Fox.glb"), "--rig", "geometric"]
        + ["--clip", "Run", "--frames", "4", "--json"],
        env=_cli_env(prefect_home),
        capture_output=True,
        text=True,
        timeout=300,
    )
    printed = json.loads(fitted.stdout)
    (row,) = [
        r for shard in dataset.current_shards(data) for r in pq.read_table(shard).to_pylist() if r["id"] == "Fox__Run"
    ]
    assert printed["joints"] == row["joints"] and printed["success"] == row["success"]
    assert printed["mse"] == pytest.approx(row["mse"], rel=1e-5, abs=1e-12)


def test_nested_shared_data_folder(shared_data, tmp_path, prefect_home):
    """The whole nested ``shared/data`` (glTF, FBX, BVH, PC2, uid lists, licences): exit 0, every GLB
    clip fitted or flagged static, every other entry listed with its reason."""
    data = tmp_path / "data"
    summary = _cli_run(
        prefect_home, shared_data, data, "--kind", "generic", "--rig", "motion", "--frames", "4", "--windows", "first"
    )
    assert summary["total"] > 50 and summary["skeleton_motion"] >= 1
    _every_entry_accounted_for(shared_data, summary, data)
    _glb_clips_fitted(data)
    assert "SHA256SUMS" in {Path(s["path"]).name for s in summary["skipped"]}
