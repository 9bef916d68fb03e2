"""Preprocessing cache: parallel, atomic, resumable, and keyed on the settings that shape its content."""

from __future__ import annotations

import hashlib
import json
import logging
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

from datamodules.errors import DataError
from datamodules.parallel import parallel_map
from datamodules.scene import SceneArrays

log = logging.getLogger(__name__)

#: Bump when the extractors change what they write, so that old caches are rebuilt.
CACHE_FORMAT_VERSION = 2  # 2: agent sizes and drivable areas


@dataclass(frozen=True)
class Source:
    """One unit of raw input (an AV2 scenario folder, an inD recording's split part) that yields scenes."""

    source_id: str
    path: str
    split: str


def settings_key(settings: dict) -> str:
    """A short stable hash of the settings (and the cache format version)."""
    payload = json.dumps({"version": CACHE_FORMAT_VERSION, **settings}, sort_keys=True, default=str)
    return hashlib.sha256(payload.encode()).hexdigest()[:12]


def write_json_atomic(path: Path, payload: object) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as handle:
            json.dump(payload, handle)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


Extractor = Callable[[Source], list[SceneArrays]]


def _process_source(extract: Extractor, source: Source, split_dir: Path, skip_bad: bool) -> dict:
    """Extract one source and write its scenes, then its completion marker, each atomically."""
    try:
        scenes = extract(source)
    except DataError as error:
        if not skip_bad:
            raise
        record = {"scenes": [], "error": str(error)}
    else:
        names = []
        for scene in scenes:
            name = f"{scene.scenario_id}.npz"
            scene.save(split_dir / name)
            names.append(name)
        record = {"scenes": names, "error": None}
    write_json_atomic(split_dir / "_done" / f"{source.source_id}.json", record)
    return record


def _process_job(job: tuple) -> dict:
    return _process_source(*job)


class SceneCache:
    """Scenes of one dataset under ``root/<name>-<settings hash>/<split>/``.

    A source counts as done once its marker ``_done/<source_id>.json`` exists; the marker is written last, so a
    killed run redoes at most the sources it was working on, and never reads a half-written file.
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

        Raises
        ------
        DataError
            From the first bad source, unless ``skip_bad``; then bad sources are logged and counted.
        """
        split_dir = self.split_dir(split)
        (split_dir / "_done").mkdir(parents=True, exist_ok=True)
        settings_file = self.directory / "settings.json"
        if not settings_file.exists():
            write_json_atomic(settings_file, self.settings)
        todo = [s for s in sources if not (split_dir / "_done" / f"{s.source_id}.json").exists()]
        if todo:
            jobs = [(extract, source, split_dir, skip_bad) for source in todo]
            desc = f"preprocessing {split} ({len(sources) - len(todo)} of {len(sources)} cached)"
            for _ in parallel_map(_process_job, jobs, num_workers=num_workers, desc=desc, chunksize=4):
                pass
        return self.collect(split, sources)

    def collect(self, split: str, sources: Sequence[Source]) -> list[Path]:
        split_dir = self.split_dir(split)
        files, failures = [], []
        for source in sources:
            record = json.loads((split_dir / "_done" / f"{source.source_id}.json").read_text())
            if record["error"]:
                failures.append(record["error"])
            files.extend(split_dir / name for name in record["scenes"])
        if failures:
            log.warning("skipped %d bad source(s) in split %r; first: %s", len(failures), split, failures[0])
        self.num_skipped = len(failures)
        return files
