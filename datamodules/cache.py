"""Preprocessing cache: parallel, atomic, resumable, and keyed on the settings that shape its content."""

from __future__ import annotations

import hashlib
import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

from datamodules.errors import DataError
from datamodules.parallel import parallel_map
from datamodules.scene import SceneArrays, remove_stale_temp_files, write_atomic

log = logging.getLogger(__name__)

#: Bump when the extractors change what they write, so that old caches are rebuilt.
CACHE_FORMAT_VERSION = 3  # 2: agent sizes and drivable areas; 3: drivable areas near every scored agent


@dataclass(frozen=True)
class Source:
    """One unit of raw input (an AV2 scenario folder, an inD recording's split part) that yields scenes.

    ``inputs`` are the further files its extraction reads beside ``path`` (a recording's metadata files), absent
    ones included: a change to any of them, or one appearing, re-extracts the source (:func:`inputs_fingerprint`).
    """

    source_id: str
    path: str
    split: str
    inputs: tuple[str, ...] = ()


def settings_key(settings: dict) -> str:
    """A short stable hash of the settings (and the cache format version)."""
    payload = json.dumps({"version": CACHE_FORMAT_VERSION, **settings}, sort_keys=True, default=str)
    return hashlib.sha256(payload.encode()).hexdigest()[:12]


def write_json_atomic(path: Path, payload: object, indent: int | None = None) -> None:
    write_atomic(path, lambda handle: handle.write(json.dumps(payload, indent=indent).encode()))


Extractor = Callable[[Source], list[SceneArrays]]


def source_fingerprint(path: str | Path) -> list[list]:
    """``[name, size, mtime_ns]`` of a source's file, or of each visible file of its folder: a source rewritten in
    place (a dataset regenerated into the same folder) no longer matches its cached scenes."""
    path = Path(path)
    files = sorted(p for p in path.iterdir() if p.is_file() and not p.name.startswith(".")) if path.is_dir() else [path]
    return [[p.name, *(lambda st: (st.st_size, st.st_mtime_ns))(p.stat())] for p in files if p.exists()]


def inputs_fingerprint(source: Source) -> list[list]:
    """:func:`source_fingerprint` of the source's path and of each of its :attr:`Source.inputs` that exists."""
    return [entry for path in (source.path, *source.inputs) for entry in source_fingerprint(path)]


def _process_source(extract: Extractor, source: Source, split_dir: Path, skip_bad: bool) -> dict:
    """Extract one source and write its scenes, then its completion marker, each atomically.

    Without ``skip_bad`` a :class:`DataError` propagates (it pickles, so it reaches the parent from a worker);
    with it, the marker records the file and the problem, and the source yields no scenes.
    """
    fingerprint = inputs_fingerprint(source)  # before reading: a change during extraction is caught next run
    try:
        scenes = extract(source)
    except DataError as error:
        if not skip_bad:
            raise
        record = {"scenes": [], "sizes": [], "error": str(error), "path": error.path, "problem": error.problem}
    except Exception as error:
        # A bug, not bad data: stop either way, but say which source it was working on.
        error.add_note(f"while preprocessing source {source.source_id!r} ({source.path})")
        raise
    else:
        names, sizes = [], []
        for scene in scenes:
            name = f"{scene.scenario_id}.npz"
            scene.save(split_dir / name)
            names.append(name)
            sizes.append((split_dir / name).stat().st_size)
        # The sizes tell a scene file a crash cut short (scene files are not fsynced) from the one written.
        record = {"scenes": names, "sizes": sizes, "error": None}
    write_json_atomic(split_dir / "_done" / f"{source.source_id}.json", {**record, "source": fingerprint})
    return record


def _read_marker(marker: Path) -> dict | None:
    """A completion marker's record, or None (with a warning) when it is not one: a crash can leave an empty or
    garbled file where the rename reached the disk before the data."""
    try:
        record = json.loads(marker.read_bytes())
        scenes = record.get("scenes") if isinstance(record, dict) else None
        # Each scene a file name: a name of another type (a garbled marker that is still JSON) was a TypeError.
        if isinstance(scenes, list) and all(isinstance(name, str) for name in scenes) and "error" in record:
            return record
        problem = "not a marker record"
    except (OSError, ValueError) as error:  # JSONDecodeError and UnicodeDecodeError are ValueErrors
        problem = str(error)
    log.warning("ignoring the unreadable cache marker %s (%s); its source is extracted again", marker, problem)
    return None


def _intact(path: Path, written_size: int | None) -> bool:
    """Whether a cached scene file is there, not empty and, where its marker records it, of the size written."""
    try:
        size = path.stat().st_size
    except OSError:
        return False
    return size > 0 and (written_size is None or size == written_size)


def _written_sizes(record: dict) -> list:
    """The size of each of a marker's scene files as written, or None for each where the marker has none (one of
    an older cache)."""
    sizes = record.get("sizes")
    if isinstance(sizes, list) and len(sizes) == len(record["scenes"]):
        return sizes
    return [None] * len(record["scenes"])


def _process_job(job: tuple) -> dict:
    return _process_source(*job)


class SceneCache:
    """Scenes of one dataset under ``root/<name>-<settings hash>/<split>/``.

    A source counts as done once its marker ``_done/<source_id>.json`` exists; the marker is written last, so a
    killed run redoes at most the sources it was working on, and never reads a half-written file. The temporary
    files its killed writers left are removed by the next build of the split.
    """

    def __init__(self, root: str | Path, name: str, settings: dict):
        self.settings = settings
        self.num_skipped = 0
        self.directory = Path(root) / f"{name}-{settings_key(settings)}"

    def split_dir(self, split: str) -> Path:
        return self.directory / split

    def build(
        self,
        split: str,
        sources: Sequence[Source],
        extract: Extractor,
        *,
        num_workers: int | None = None,
        skip_bad: bool = False,
    ) -> list[Path]:
        """Extract every source not yet done, in parallel with a progress bar; return the split's scene files.

        One rule for bad sources, in the parent and in worker processes alike:

        * without ``skip_bad``, the first bad source stops the run with its :class:`DataError` (file and problem).
          A source recorded as bad by an earlier ``skip_bad`` run is extracted again, so it raises too (or is
          read, if it was fixed);
        * with ``skip_bad``, bad sources are skipped, counted (:attr:`num_skipped`) and listed with their reasons
          in :meth:`skipped_report` (``<cache>/skipped_<split>.json``, beside the split's folder).

        Raises
        ------
        DataError
            From the first bad source, unless ``skip_bad``.
        """
        split_dir = self.split_dir(split)
        (split_dir / "_done").mkdir(parents=True, exist_ok=True)
        for folder in (split_dir, split_dir / "_done"):
            remove_stale_temp_files(folder)  # what killed runs left mid-write (a scene file each): never renamed
        settings_file = self.directory / "settings.json"
        if not settings_file.exists():
            write_json_atomic(settings_file, self.settings)
        todo = [s for s in sources if not self._done(split_dir, s, skip_bad)]
        if todo:
            jobs = [(extract, source, split_dir, skip_bad) for source in todo]
            desc = f"preprocessing {split} ({len(sources) - len(todo)} of {len(sources)} cached)"
            for _ in parallel_map(_process_job, jobs, num_workers=num_workers, desc=desc, chunksize=4):
                pass
        return self.collect(split, sources, skip_bad=skip_bad)

    @staticmethod
    def _done(split_dir: Path, source: Source, skip_bad: bool) -> bool:
        marker = split_dir / "_done" / f"{source.source_id}.json"
        if not marker.exists():
            return False
        record = _read_marker(marker)
        if record is None:
            return False
        if record.get("source") != inputs_fingerprint(source):
            return False  # the source changed since it was cached
        damaged = [name for name, size in zip(record["scenes"], _written_sizes(record))
                   if not _intact(split_dir / name, size)]  # fmt: skip
        if damaged:
            # Deleted by hand, or emptied or cut short by a crash before the data reached the disk: extract again.
            log.warning("%s lists %d scene file(s) that are missing, empty or not of the size written (first: %s); "
                        "extracting %s again", marker, len(damaged), damaged[0], source.path)
            return False
        return skip_bad or not record["error"]

    def skipped_report(self, split: str) -> Path:
        """The JSON file listing the sources of ``split`` skipped as bad, with their reasons."""
        return self.directory / f"skipped_{split}.json"

    def collect(self, split: str, sources: Sequence[Source], *, skip_bad: bool = True) -> list[Path]:
        split_dir = self.split_dir(split)
        files, failures = [], []
        for source in sources:
            marker = split_dir / "_done" / f"{source.source_id}.json"
            record = _read_marker(marker)
            if record is None:
                raise DataError(marker, "cache marker missing or unreadable after the build; delete it to redo the source")
            if record["error"]:
                if not skip_bad:
                    raise DataError(record.get("path", source.path), record.get("problem", record["error"]))
                failures.append(
                    {
                        "source_id": source.source_id,
                        "path": record.get("path", source.path),
                        "problem": record.get("problem", record["error"]),
                    }
                )
            files.extend(split_dir / name for name in record["scenes"])
        self.num_skipped = len(failures)
        if skip_bad:
            report = self.skipped_report(split)
            write_json_atomic(report, {"split": split, "num_sources": len(sources), "num_skipped": len(failures),
                                       "skipped": failures})
            if failures:
                first = failures[0]
                log.warning("skipped %d bad source(s) of %d in split %r (listed in %s); first: %s: %s",
                            len(failures), len(sources), split, report, first["path"], first["problem"])
        return files
