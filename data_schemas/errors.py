"""The one error type that readers and stages raise for bad input."""

from __future__ import annotations

import os


class InputError(ValueError):
    """Bad input: names the file and the problem in one line (``<file>: <problem>``)."""

    def __init__(self, source: str | os.PathLike[str], problem: str):
        self.source = str(source)
        self.problem = problem
        super().__init__(f"{self.source}: {problem}")
