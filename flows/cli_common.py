"""What every ``skelgen4d`` command shares: option parsers, the JSON/human output, the failure of a
single-input command, and the Prefect API a flow command talks to.

The commands live in :mod:`.cli_stage1`, :mod:`.cli_bench`, :mod:`.cli_stage2` and :mod:`.cli_ops`;
:mod:`.cli` puts them on the ``skelgen4d`` group.
"""

from __future__ import annotations

import json
import logging

import click

from ..data_schemas.errors import InputError


def _frames_option(value: str) -> int | None:
    if value == "all":
        return None
    try:
        frames = int(value)
    except ValueError as exc:
        raise click.BadParameter("an integer or 'all'") from exc
    if frames <= 0:
        raise click.BadParameter("must be positive")
    return frames


def _clip_option(value: str | None) -> str | int | None:
    return int(value) if value is not None and value.isdigit() else value


class _InputErrorsInWords(logging.Filter):
    """Prefect logs a failed run's exception with its traceback; bad input is said once, in words."""

    def filter(self, record: logging.LogRecord) -> bool:
        if record.exc_info and isinstance(record.exc_info[1], InputError):
            record.exc_info, record.exc_text = None, None
        return True


def _flow_server():
    """The Prefect API a flow command talks to: ``PREFECT_API_URL`` when set, else an ephemeral API
    server that this process starts and owns, so it stops with the command, even after ``kill -9``
    (Prefect's own ephemeral server outlived 3 of 3 killed runs).

    Called after the flow module is imported (Prefect has configured its log handlers by then): those
    handlers drop the traceback of an :class:`InputError`, which :func:`run` prints as one line.
    """
    from .server import ephemeral_server

    quiet = _InputErrorsInWords()
    for name in [*logging.root.manager.loggerDict, ""]:
        logger = logging.getLogger(name)
        for handler in logger.handlers if isinstance(logger, logging.Logger) else []:
            if not any(isinstance(f, _InputErrorsInWords) for f in handler.filters):
                handler.addFilter(quiet)
    return ephemeral_server()


def _emit(payload: dict, as_json: bool, human: str) -> None:
    if as_json:
        click.echo(json.dumps(payload))
    else:
        click.echo(human)


def _fail_json(exc: InputError, as_json: bool, **fields) -> None:
    """A single-input command's failure: with ``--json`` one JSON object on stdout (exit 0), else raise."""
    if not as_json:
        raise exc
    logging.getLogger("skelgen4d").warning("failed: %s", exc)
    click.echo(json.dumps({"error": str(exc), "source": exc.source, "problem": exc.problem, **fields}))
