"""What generated a folder: the generator's settings, recorded in ``generator.json`` before any data is written, so
that a later run with other settings (another seed, count, length or demand) never adds its data to the folder.

Every generator runs inside :func:`generating_into`. A run with the same settings goes on where an earlier one (killed,
say) stopped: the AV2 generator skips the scenarios already complete, the recording generators the recordings an
earlier run finished (:func:`finished_part`); a run with other settings stops with a
:class:`~datamodules.errors.DataError` naming the folder and both settings, before it writes anything.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
from pathlib import Path

from datamodules.errors import DataError
from datamodules.json_text import without_bom
from datamodules.scene import write_atomic

#: The marker file in a generated folder's root.
GENERATOR_FILE = "generator.json"
#: The folder of a generated folder's per-recording completion markers (hidden: no dataset reader lists it).
FINISHED_FOLDER = ".finished"
#: The summary a generator writes into the folder's root once every file is written: the generation is complete.
SUMMARY_FILE = "generation.json"


def demand_setting(level) -> dict | str:
    """A :class:`~datamodules.generate.demand.DemandLevel` as a marker value (``"default"`` for None)."""
    return "default" if level is None else dataclasses.asdict(level)


@contextlib.contextmanager
def generating_into(out: str | Path, settings: dict):
    """Generate into ``out`` (:func:`claim_folder`); a run that fails before writing any data takes its new marker
    back, so that a failed run into a new folder leaves nothing behind.

    Raises
    ------
    DataError
        As :func:`claim_folder`, before anything is written.
    """
    out = Path(out)
    created = claim_folder(out, settings)
    try:
        yield
    except BaseException:
        if created and all(p.is_dir() or p.name == GENERATOR_FILE for p in out.rglob("*")):
            (out / GENERATOR_FILE).unlink(missing_ok=True)
        raise


def claim_folder(out: str | Path, settings: dict) -> bool:
    """Record ``settings`` (JSON values, ``generator`` among them) in ``out/generator.json``, or check that a folder
    already holding one was generated with the same settings.

    A folder without the marker (empty, or written before markers existed) is claimed. The marker is written
    atomically, before any data, so a killed run leaves its settings behind too.

    Returns
    -------
    bool
        Whether the marker was written now (False: it was there, with the same settings).

    Raises
    ------
    DataError
        If ``out`` was generated with other settings (the message names both and the remedy), or its marker is
        unreadable.
    """
    out = Path(out)
    wanted = json.loads(json.dumps(settings))  # tuples as lists, as they come back from the file
    path = out / GENERATOR_FILE
    if path.is_file():
        try:
            recorded = json.loads(without_bom(path.read_bytes()))  # bytes: JSON is UTF-8 whatever the locale
        except (OSError, UnicodeDecodeError, ValueError) as error:
            raise DataError(path, f"unreadable generator settings ({error}): it says what generated {out}; "
                                  f"generate into another folder, or delete {out} to generate it anew") from None
        if recorded != wanted:
            raise DataError(out, f"holds data generated with other settings ({_differences(recorded, wanted)}; "
                                 f"there {_settings(recorded)}, now {_settings(wanted)}): adding to it would mix two "
                                 f"datasets; generate into another folder (--out), or delete {out} to generate it "
                                 f"anew")  # fmt: skip
        return False
    out.mkdir(parents=True, exist_ok=True)
    write_atomic(path, lambda handle: handle.write(json.dumps(wanted, indent=2).encode()))
    return True


def _differences(recorded, wanted: dict) -> str:
    if not isinstance(recorded, dict):
        return f"{GENERATOR_FILE} holds no settings"
    keys = [k for k in {**recorded, **wanted} if recorded.get(k) != wanted.get(k)]
    return ", ".join(f"{k} {json.dumps(recorded.get(k))} there, {json.dumps(wanted.get(k))} now" for k in keys)


def _settings(settings) -> str:
    return json.dumps(settings, separators=(", ", ": "))


def _finished_marker(out: str | Path, name: str) -> Path:
    return Path(out) / FINISHED_FOLDER / f"{name}.json"


def finished_part(out: str | Path, name: str) -> dict | None:
    """The summary :func:`record_finished` recorded for part ``name`` of the folder ``out`` (a recording), or None
    where that part is still to be written: no marker (a run killed before it finished the part), an unreadable one,
    or one of its files gone since.

    :func:`claim_folder` has checked that ``out`` holds data of these settings, so a finished part is the part this
    run would write, byte for byte.
    """
    try:
        record = json.loads(_finished_marker(out, name).read_bytes())
    except (OSError, ValueError):  # JSONDecodeError and UnicodeDecodeError are ValueErrors
        return None
    if not isinstance(record, dict) or not isinstance(record.get("summary"), dict):
        return None
    if not isinstance(record.get("files"), list):
        return None
    if not all(isinstance(file, str) and (Path(out) / file).is_file() for file in record["files"]):
        return None
    return record["summary"]


def record_finished(out: str | Path, name: str, summary: dict, files: list[Path]) -> dict:
    """Record that part ``name`` of ``out`` is complete: its ``summary`` (JSON values) and its ``files``, each
    already written whole. The marker is written last, atomically, so a run killed at any point before leaves the
    part to be written again, never a part taken as finished with a file missing. Returns ``summary``."""
    relative = [str(Path(file).relative_to(out)) for file in files]
    record = {"summary": summary, "files": relative}
    write_atomic(_finished_marker(out, name), lambda handle: handle.write(json.dumps(record, indent=1).encode()))
    return summary


def write_summary(out: str | Path, summary: dict) -> dict:
    """Write a generator's ``summary`` (JSON values) to ``out/generation.json`` atomically, as its last file: a folder
    without one was left by a run that did not finish (:func:`unfinished_generation`). Returns ``summary``."""
    write_atomic(Path(out) / SUMMARY_FILE, lambda handle: handle.write(json.dumps(summary, indent=2).encode()))
    return summary


def unfinished_generation(root: str | Path) -> str | None:
    """What to say of a folder a generator began and did not finish (killed, say: ``generator.json`` is there, its
    ``generation.json`` is not), which holds only part of the data its settings ask for; None for any other folder
    (a finished generation, a real download)."""
    root = Path(root)
    if not (root / GENERATOR_FILE).is_file() or (root / SUMMARY_FILE).is_file():
        return None
    try:
        settings = json.loads(without_bom((root / GENERATOR_FILE).read_bytes()))
    except (OSError, UnicodeDecodeError, ValueError):
        settings = None
    generator = settings.get("generator", "") if isinstance(settings, dict) else ""
    return (f"{root} was generated by a `vrd generate {generator}` that did not finish (killed?): it holds part of "
            f"the data of its {GENERATOR_FILE} ({_settings(settings)}), and no {SUMMARY_FILE}; run that `vrd generate` "
            f"into it again to finish it (what is complete is kept; an AV2 folder generated before generators wrote "
            f"{SUMMARY_FILE} gets it so, in seconds)")


def write_if_changed(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (:func:`datamodules.scene.write_atomic`) unless the file holds exactly
    ``data`` already. A rerun (one finishing a killed generation) then leaves a file it would write again, and its
    modification time, as they were: the DataModules' preprocessing caches, keyed on their sources' sizes and
    modification times (a map, a case file), stay valid."""
    path = Path(path)
    try:
        if path.stat().st_size == len(data) and path.read_bytes() == data:
            return
    except OSError:  # not there (or unreadable): written
        pass
    write_atomic(path, lambda handle: handle.write(data))
