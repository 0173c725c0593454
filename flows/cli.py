"""The ``skelgen4d`` command line.

Every command takes ``--json``: one JSON object on stdout, logs on stderr. A command exits 0 when it
ran, even if some inputs failed (they are listed in the output), and non-zero when it could not run.

The commands are in :mod:`.cli_stage1` (ingest, rig, fit, dataset, export), :mod:`.cli_bench`
(bench), :mod:`.cli_stage2` (zoo, train, animate, eval, demo) and :mod:`.cli_ops` (server, serve,
edit); what they share is in :mod:`.cli_common`. Each module lists its commands in ``COMMANDS``.
"""

from __future__ import annotations

import json
import logging
import sys

import click

from ..data_schemas.errors import InputError
from . import cli_bench, cli_ops, cli_stage1, cli_stage2
from .cli_common import _clip_option, _emit, _fail_json, _flow_server, _frames_option, _InputErrorsInWords

__all__ = [
    "_InputErrorsInWords",
    "_clip_option",
    "_emit",
    "_fail_json",
    "_flow_server",
    "_frames_option",
    "main",
    "run",
]


@click.group()
@click.option("-v", "--verbose", is_flag=True, help="Debug logging on stderr.")
def main(verbose: bool) -> None:
    """skelgen4d: animated meshes to skeleton motion, and text-driven skeletal animation."""
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.INFO,
        stream=sys.stderr,
        format="%(levelname)s %(name)s: %(message)s",
    )
    if not verbose:  # one line per HTTP call to the local Prefect API drowns the run's own log
        for noisy in ("httpx", "httpcore", "sentence_transformers"):
            logging.getLogger(noisy).setLevel(logging.WARNING)


for _command in [*cli_stage1.COMMANDS, *cli_bench.COMMANDS, *cli_stage2.COMMANDS, *cli_ops.COMMANDS]:
    main.add_command(_command)


def run() -> None:
    """Entry point: a command that could not run (bad input it cannot report per file, a locked or
    unwritable data root, a damaged checkpoint) exits 2 with one clear line on stderr and, with
    ``--json``, one JSON object ``{"error": ...}`` on stdout, never a traceback."""
    try:
        main(standalone_mode=True)
    except (InputError, OSError) as exc:
        if isinstance(exc, InputError):
            message = str(exc)
        else:  # a file-system refusal outside the checked paths: name the file and the reason
            message = f"{exc.filename or 'skelgen4d'}: {exc.strerror or exc}"
        if "--json" in sys.argv[1:]:
            click.echo(json.dumps({"error": message}))
        click.echo(f"error: {message}", err=True)
        sys.exit(2)


if __name__ == "__main__":
    run()
