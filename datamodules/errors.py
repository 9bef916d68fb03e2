"""Errors raised on bad input data."""

from __future__ import annotations


class DataError(ValueError):
    """A file or scenario that cannot be read; the message names the path and what is wrong.

    It pickles with both of its fields, so a worker process of the preprocessing pool can raise it to the parent.
    """

    def __init__(self, path: object, problem: str):
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")

    def __reduce__(self):
        # Exception's default rebuilds from ``self.args`` (the one message), which this __init__ does not take.
        return (type(self), (self.path, self.problem), self.__dict__)


class NoSourcesError(DataError, FileNotFoundError):
    """A split with nothing to read under the data root (an empty folder, or one of another dataset's layout)."""


class SettingsError(ValueError):
    """A setting (on the command line or in a config) that breaks a constraint, or contradicts another setting or
    the data; the message names the setting, its value and the constraint."""
