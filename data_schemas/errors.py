"""The one error type that readers and stages raise for bad input."""

from __future__ import annotations

import os


class InputError(ValueError):
    """Bad input: names the file and the problem in one line (``<file>: <problem>``).

    Attributes
    ----------
    source : the file (or folder) at fault, as given
    problem : what is wrong with it, in words
    """

    def __init__(self, source: str | os.PathLike[str], problem: str):
        self.source = str(source)
        self.problem = problem
        super().__init__(f"{self.source}: {problem}")

    def __reduce__(self) -> tuple[type[InputError], tuple[str, str]]:
        # process pools pickle errors back to the parent: rebuild from both fields, not the message
        return (type(self), (self.source, self.problem))
