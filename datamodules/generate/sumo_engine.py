"""Run Eclipse SUMO's command-line tools (``netconvert``, ``sumo``) and read what they write.

The binaries come from the ``eclipse-sumo`` wheel (``sumo.SUMO_HOME``), never from ``PATH``, so the version that runs
is the one ``pyproject.toml`` pins. A failing tool raises :class:`SumoError`, which names the command and quotes SUMO's
own message.
"""

from __future__ import annotations

import os
import subprocess
from pathlib import Path
from typing import Sequence

import numpy as np

#: The pinned SUMO release (pyproject.toml pins the same).
SUMO_VERSION = "1.28.0"
#: Seconds a single tool call may take before it is treated as hung.
TOOL_TIMEOUT_S = 600.0


class SumoError(RuntimeError):
    """A SUMO tool failed: ``command`` is what ran, ``output`` what SUMO printed."""

    def __init__(self, command: Sequence[str], problem: str, output: str = ""):
        self.command = list(command)
        self.output = output.strip()
        text = f"{' '.join(self.command)}: {problem}"
        if self.output:
            text += "\nSUMO said:\n" + self.output[-4000:]
        super().__init__(text)


def sumo_home() -> Path:
    """``SUMO_HOME`` of the installed ``eclipse-sumo`` wheel."""
    try:
        import sumo
    except ImportError as error:  # pragma: no cover - a dependency of the project
        raise SumoError(["import sumo"], "the eclipse-sumo package is not installed (pip install eclipse-sumo)") from error
    return Path(sumo.SUMO_HOME)


def binary(name: str) -> Path:
    """The path of one SUMO binary (``sumo``, ``netconvert``, ...) shipped in the wheel."""
    path = sumo_home() / "bin" / name
    if not path.is_file():
        raise SumoError([str(path)], f"SUMO binary {name!r} is missing from {sumo_home()}")
    return path


def run_tool(name: str, arguments: Sequence[str], cwd: Path) -> str:
    """Run SUMO tool ``name`` with ``arguments`` in ``cwd``; returns its output, raises :class:`SumoError`.

    SUMO may print "Error:" and still exit 0 for some input problems, so both the exit status and the text count.
    """
    command = [str(binary(name)), *map(str, arguments)]
    environment = {**os.environ, "SUMO_HOME": str(sumo_home())}
    try:
        done = subprocess.run(
            command, cwd=cwd, env=environment, capture_output=True, text=True, timeout=TOOL_TIMEOUT_S, check=False
        )
    except subprocess.TimeoutExpired as error:
        raise SumoError(command, f"timed out after {TOOL_TIMEOUT_S:.0f} s", str(error.stderr or "")) from error
    except OSError as error:
        raise SumoError(command, f"could not start: {error}") from error
    output = (done.stdout or "") + (done.stderr or "")
    if done.returncode != 0:
        raise SumoError(command, f"exit status {done.returncode}", output)
    if "Error:" in output:
        raise SumoError(command, "SUMO reported an error", output)
    return output


def netconvert(node_file: Path, edge_file: Path, out: Path, options: Sequence[str] = ()) -> Path:
    """Build ``out`` (a ``.net.xml``) from plain node and edge files."""
    run_tool(
        "netconvert",
        ["--node-files", node_file, "--edge-files", edge_file, "--output-file", out, "--no-warnings", "true", *options],
        cwd=out.parent,
    )
    return out


#: The FCD attributes read back; SUMO names columns ``vehicle_*`` or ``person_*`` after whichever comes first.
FCD_ATTRIBUTES = ("x", "y", "angle", "type", "speed")
#: Extra FCD attributes of vehicles: the lane each is on and the front bumper's distance along it, in metres
#: (SUMO's parquet writer needs every attribute on every row, and persons have no lane: vehicle-only runs).
LANE_ATTRIBUTES = ("lane", "pos")
#: Seconds a lane change takes where a writer wants lanes changed smoothly (SUMO's default, 0, is a sideways jump
#: of a lane width in one step).
SMOOTH_LANE_CHANGE_S = 3.0


def simulate(
    net_file: Path,
    route_file: Path,
    out: Path,
    *,
    step_s: float,
    end_s: float,
    seed: int,
    lanes: bool = False,
    smooth_lane_changes: bool = False,
) -> Path:
    """Run ``sumo`` and write its floating-car data (every vehicle and person at every step) as parquet ``out``.

    ``lanes``: also write :data:`LANE_ATTRIBUTES` (vehicle-only networks). ``smooth_lane_changes``: vehicles change
    lanes over :data:`SMOOTH_LANE_CHANGE_S` instead of in one step.
    """
    attributes = FCD_ATTRIBUTES + (LANE_ATTRIBUTES if lanes else ())
    lane_options = ["--lanechange.duration", repr(SMOOTH_LANE_CHANGE_S)] if smooth_lane_changes else []
    run_tool(
        "sumo",
        [
            "--net-file", net_file,
            "--route-files", route_file,
            "--step-length", repr(float(step_s)),
            "--end", repr(float(end_s)),
            "--seed", int(seed),
            "--fcd-output", out,
            "--fcd-output.attributes", ",".join(attributes),
            "--no-step-log", "true",
            "--no-warnings", "true",
            "--duration-log.disable", "true",
            # Teleporting a stuck vehicle would make it jump: it is removed instead (its track ends).
            "--time-to-teleport", "-1",
            "--collision.action", "remove",
            *lane_options,
        ],
        cwd=out.parent,
    )  # fmt: skip
    return out


def read_fcd(path: Path) -> dict[str, np.ndarray]:
    """The FCD parquet as arrays ``time, id, x, y, angle, type, speed`` (rows of empty time steps dropped), and
    ``lane``, ``pos`` where the run wrote them (:func:`simulate` with ``lanes``).

    The column prefix (``vehicle_`` or ``person_``) follows whichever kind SUMO met first, for both kinds alike, so
    columns are matched by their attribute name.
    """
    import pyarrow.parquet as pq

    table = pq.read_table(path)
    by_attribute = {}
    for name in table.column_names:
        attribute = name if name == "timestep_time" else name.split("_", 1)[-1]
        by_attribute[attribute] = table.column(name)
    missing = {"timestep_time", "id", *FCD_ATTRIBUTES} - set(by_attribute)
    if missing:
        raise SumoError(["read", str(path)], f"FCD output lacks columns {sorted(missing)}")
    ids = by_attribute["id"]
    keep = np.asarray(ids.is_valid())
    out = {"time": np.asarray(by_attribute["timestep_time"].to_numpy(zero_copy_only=False))[keep]}
    for attribute in ("id", "type", "lane"):
        if attribute in by_attribute:
            out[attribute] = np.asarray(by_attribute[attribute].to_numpy(zero_copy_only=False), dtype=object)[keep]
    for attribute in ("x", "y", "angle", "speed", "pos"):
        if attribute not in by_attribute:
            continue
        out[attribute] = np.asarray(by_attribute[attribute].to_numpy(zero_copy_only=False), dtype=np.float64)[keep]
    return out
