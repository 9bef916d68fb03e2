"""Errors raised on bad input data."""

from __future__ import annotations


class DataError(ValueError):
    """A file or scenario that cannot be read; the message names the path and what is wrong."""

    def __init__(self, path: object, problem: str):
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")
