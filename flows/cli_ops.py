"""Operations and tools: ``server`` (the Prefect dashboard), ``serve`` (the deployments) and ``edit ...``."""

from __future__ import annotations

import sys
from pathlib import Path

import click

from .cli_common import _emit


@click.command("server")
@click.option("--host", default="127.0.0.1", show_default=True)
@click.option(
    "--port",
    type=int,
    default=4200,
    show_default=True,
    help="Sets PREFECT_SERVER_API_PORT, so the UI calls the right port.",
)
@click.option(
    "--database-url",
    default=None,
    help="postgresql+asyncpg://USER:PASSWORD@HOST:5432/DB (default $PREFECT_API_DATABASE_CONNECTION_URL, else SQLite).",
)
@click.option("--home", type=click.Path(file_okay=False), default=None, help="PREFECT_HOME of the server.")
@click.option("--ui-api-url", default=None, help="API URL as the browser reaches it (for a non-loopback --host).")
def server(host, port, database_url, home, ui_api_url) -> None:
    """Start a Prefect server (the dashboard) on 127.0.0.1 by default."""
    from .server import start_server

    sys.exit(
        start_server(host=host, port=port, database_url=database_url, foreground=True, home=home, ui_api_url=ui_api_url)
    )


@click.command("serve")
@click.option("--source", required=True, type=click.Path(exists=True))
@click.option("--data-root", required=True, type=click.Path(file_okay=False))
@click.option("--cron", default="0 2 * * *", show_default=True)
@click.option("--no-schedule", is_flag=True)
@click.option("--timezone", default="UTC", show_default=True)
@click.option("--runner", type=click.Choice(["threads", "processes", "dask"]), default=None)
@click.option("--workers", type=int, default=None)
@click.option("--dask-address", default=None)
@click.option("--frames", type=int, default=None)
@click.option("--limit", type=int, default=None, help="At most N runs at once.")
@click.option("--no-training", is_flag=True)
def serve(
    source, data_root, cron, no_schedule, timezone, runner, workers, dask_address, frames, limit, no_training
) -> None:
    """Serve the deployments (nightly dataset processing; training) against PREFECT_API_URL."""
    from .deployments import serve_deployments

    serve_deployments(
        str(Path(source).resolve()),
        str(Path(data_root).resolve()),
        None if no_schedule else cron,
        timezone,
        limit=limit,
        runner=runner,
        workers=workers,
        dask_address=dask_address,
        frames=frames,
        include_training=False if no_training else None,
    )


@click.group("edit")
def edit_group() -> None:
    """Edit motions in skeleton space (BVH or motion .npz in, BVH or .npz out; bone lengths kept)."""


def _save_motion(motion, out: str, as_json: bool, what: str) -> None:
    from ..tasks.export.bvh_writer import write_bvh

    path = Path(out)
    if path.suffix.lower() == ".bvh":
        write_bvh(path, motion)
    else:
        motion.save(path)
    _emit(
        {"out": str(path), "frames": motion.frames, "joints": motion.num_joints, "edit": what}, as_json, f"wrote {path}"
    )


@edit_group.command("compose")
@click.argument("base")
@click.argument("other")
@click.option("--joints", required=True, help="Comma-separated subtree roots that move as in OTHER.")
@click.option("--out", required=True)
@click.option("--json", "as_json", is_flag=True)
def edit_compose(base, other, joints, out, as_json) -> None:
    """Subtrees under --joints from OTHER, everything else from BASE."""
    from ..tasks import edit

    _save_motion(
        edit.compose(edit.load_motion(base), edit.load_motion(other), joints.split(",")), out, as_json, "compose"
    )


@edit_group.command("rescale")
@click.argument("motion")
@click.option("--factor", type=float, required=True)
@click.option("--around", type=click.Choice(["rest", "mean"]), default="rest", show_default=True)
@click.option("--out", required=True)
@click.option("--json", "as_json", is_flag=True)
def edit_rescale(motion, factor, around, out, as_json) -> None:
    """Scale the motion's amplitude around the rest or mean pose."""
    from ..tasks import edit

    _save_motion(edit.rescale(edit.load_motion(motion), factor, around), out, as_json, "rescale")


@edit_group.command("freeze")
@click.argument("motion")
@click.option("--joints", required=True, help="Comma-separated subtree roots to hold or replace.")
@click.option("--frame", type=int, default=None, help="Hold this frame's pose (default: the rest pose).")
@click.option("--source", default=None, help="Replace the subtrees' rotations from this motion instead.")
@click.option("--out", required=True)
@click.option("--json", "as_json", is_flag=True)
def edit_freeze(motion, joints, frame, source, out, as_json) -> None:
    """Hold a body part still, or drive it from another motion."""
    from ..tasks import edit

    other = edit.load_motion(source) if source else None
    _save_motion(
        edit.freeze(edit.load_motion(motion), joints.split(","), frame=frame, source=other), out, as_json, "freeze"
    )


# Put on the ``skelgen4d`` group by :mod:`.cli`.
COMMANDS = [
    server,
    serve,
    edit_group,
]
