"""The batch's task store: each finished task's record, under a key made from everything it read.

A batch (:mod:`mhe.batch`) is resumable: when a task finishes, its outputs are
written (atomically) and then its record, ``DIR/.tasks/<key>.json``. The key
is the SHA-256 of a JSON document of the task's inputs: the content hash of
every file it reads, its options, and the package version. A rerun computes
each task's key again; a key with a record whose outputs are still there, byte
for byte (their SHA-256 is in the record), is done and skipped; any other task
runs. So an output deleted or replaced by hand (a calibration.json copied from
another rig) is recomputed, never taken for the task's own. So a changed log recomputes that log's
estimates only; a changed calibration trial recomputes that rig's
identification and, since its key is part of theirs, its estimates.

Only tasks that succeeded are recorded: a failed one (a bad file, a solver
that did not converge, a worker that died) runs again on the next run.

Records are written after the outputs they name, each atomically: a run
killed at any instant leaves either a complete record whose outputs exist, or
no record (the task runs again).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

from pendulum_rig.atomic import make_dirs, write_text_atomic
from pendulum_rig.errors import DataError

__all__ = ["TaskStore", "file_digest", "task_key"]

_CHUNK = 1 << 20


def file_digest(path: str | Path) -> str:
    """The SHA-256 of a file's bytes (hex), read in 1 MiB chunks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(_CHUNK):
            h.update(chunk)
    return h.hexdigest()


def task_key(kind: str, inputs: dict, *, version: str) -> str:
    """The key of a task: SHA-256 of its kind, its inputs (JSON, sorted keys) and the package version."""
    text = json.dumps({"kind": kind, "inputs": inputs, "version": version}, sort_keys=True, default=str)
    return f"{kind}-{hashlib.sha256(text.encode()).hexdigest()[:32]}"


class TaskStore:
    """Records of finished tasks in ``DIR/.tasks``, one JSON file per key.

    Parameters
    ----------
    folder : str or Path
        The batch's output folder; the store is its ``.tasks`` subfolder.
    force : bool, default False, keyword-only
        Ignore every record (recompute all); new records replace the old.
    """

    def __init__(self, folder: str | Path, *, force: bool = False):
        self.root = Path(folder)
        self.folder = self.root / ".tasks"
        make_dirs(self.folder)
        self.force = force

    def _path(self, key: str) -> Path:
        return self.folder / f"{key}.json"

    def get(self, key: str) -> dict | None:
        """The record of a finished task, or None: not run, ``force``, or an output missing or changed."""
        if self.force:
            return None
        path = self._path(key)
        try:
            record = json.loads(path.read_text())
        except FileNotFoundError:
            return None
        except (OSError, ValueError) as exc:
            # written atomically, so unreadable means damaged by hand: not done, and said so
            raise DataError(path, "task record", "a JSON record written by `pendulum-mhe batch` "
                            "(delete it, or rerun with --force)", f"{type(exc).__name__}: {exc}") from exc
        for rel, digest in record.get("digests", {}).items():
            out = self.root / rel
            if not out.is_file() or file_digest(out) != digest:
                return None
        return record

    def put(self, key: str, record: dict) -> None:
        """Store a finished task's record (atomically), once its ``outputs`` (paths relative to the
        batch's folder) are written: their SHA-256 goes with it."""
        digests = {rel: file_digest(self.root / rel) for rel in record.get("outputs", [])}
        write_text_atomic(self._path(key), json.dumps({**record, "digests": digests}, sort_keys=True,
                                                      default=_jsonable) + "\n")


def _jsonable(value):
    """numpy scalars and paths in a record (everything else is JSON already)."""
    if hasattr(value, "item"):
        return value.item()
    return str(value)
