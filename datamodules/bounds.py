"""Physical bounds on an agent's state: the one definition, for the dataset readers and the forecast service.

A position, speed or size past them is corrupt, not a fast or far agent: read on, it becomes ``inf`` in a scene's float32
arrays (1e308 m in one row of a track put ``inf`` in every scene that saw the row) or a forecast that overflows. The
readers do not bound headings: a file's angle may be unwrapped (a track that circles), and the scene wraps it.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

#: Any fixed metric frame: UTM-sized coordinates fit.
MAX_COORDINATE_M = 1.0e7
#: 360 km/h.
MAX_SPEED_MPS = 100.0
#: Headings in radians; wrap larger ones into [-2 pi, 2 pi].
MAX_HEADING_RAD = 7.0
#: An agent's box length or width: four times a 25 m articulated truck.
MAX_AGENT_SIZE_M = 100.0


class OutOfBounds(NamedTuple):
    """The first value past its bound: its row, column, value and the bound."""

    row: int
    column: str
    value: float
    bound: float

    @property
    def problem(self) -> str:
        """What is wrong, as the service says it: ``vx is 1e+308; the bound is +-100``."""
        return f"{self.column} is {self.value:.6g}; the bound is +-{self.bound:g}"


def first_out_of_bounds(columns: dict[str, tuple[np.ndarray, float]]) -> OutOfBounds | None:
    """The first row at which a column (name -> (values, bound)) holds a value whose magnitude exceeds its bound;
    at one row, the first such column. NaN is left to the readers' own checks (some columns may be empty where a
    file has no value). None when every value is within its bound."""
    found = None
    for name, (values, bound) in columns.items():
        bad = np.abs(np.asarray(values, dtype=np.float64)) > bound
        if bad.any():
            row = int(np.argmax(bad))
            if found is None or row < found.row:
                found = OutOfBounds(row, name, float(values[row]), float(bound))
    return found


def first_size_problem(sizes: dict[str, np.ndarray]) -> str | None:
    """Where and why the first bad agent size (column name -> values, in file order) is bad, as the readers' DataError
    says it (``row 3 (line 4): width is -2; a size is not negative``), or None when every size is good.

    A size is an extent along an axis: one past :data:`MAX_AGENT_SIZE_M` is corrupt, and so is a negative one, which
    passes the magnitude bound (|-2| <= 100) and was read on as the agent's size (a box of length -4 m in its
    scenes) or, for highD's corner positions, moved the box's centre the wrong way. Zero stays valid: levelX writes
    0.0 for pedestrians and bicycles.
    """
    candidates = []
    found = first_out_of_bounds({name: (values, MAX_AGENT_SIZE_M) for name, values in sizes.items()})
    if found is not None:
        candidates.append((found.row, found.problem))
    for name, values in sizes.items():
        negative = np.asarray(values, dtype=np.float64) < 0
        if negative.any():
            row = int(np.argmax(negative))
            candidates.append((row, f"{name} is {float(values[row]):.6g}; a size is not negative"))
    if not candidates:
        return None
    row, problem = min(candidates, key=lambda candidate: candidate[0])
    return f"row {row + 1} (line {row + 2}): {problem}"
