"""Run directories: fresh per run, atomic writes, per-unit results and checkpoints.

A run directory holds::

    config.toml, config.json   the resolved configuration (``--resume`` reads the TOML;
                               the JSON writes non-finite numbers as null)
    meta.json                  experiment name, package version, command, status
    setup/seed<k>.npz          per-seed learning setup (hyperparameters, initial data, ...)
    checkpoints/<unit>.npz     state after the last completed iteration of a unit
    units/<unit>.npz           the finished unit's metrics
    metrics.npz, summary.json  everything collected, written when all units are done
    *.png                      plots

Every file is written to a temporary file in the same directory and moved into place
with :func:`os.replace`, so a killed run never leaves a half-written file.
"""

from __future__ import annotations

import datetime as _dt
import io
import json
import os
import secrets
import tempfile
import time
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

__all__ = ["RunDir", "expand_sweeps", "atomic_write_bytes", "atomic_write_text",
           "atomic_write_json", "atomic_save_npz", "load_npz", "rng_state", "restore_rng",
           "to_jsonable", "TIMESTAMP_FORMAT", "timestamp", "seconds_since"]

#: Local time as meta.json records it (``created``, ``finished``, invocation starts).
TIMESTAMP_FORMAT = "%Y-%m-%dT%H:%M:%S"


def timestamp() -> str:
    """The local time now, in :data:`TIMESTAMP_FORMAT`."""
    return time.strftime(TIMESTAMP_FORMAT)


def seconds_since(stamp: str) -> float:
    """Seconds from a :func:`timestamp` (same time zone) until now."""
    return time.time() - time.mktime(time.strptime(stamp, TIMESTAMP_FORMAT))


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` through a temporary file and ``os.replace``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as handle:
            handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def atomic_write_text(path: str | Path, text: str) -> Path:
    """Atomically write UTF-8 ``text`` to ``path``."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def to_jsonable(value: Any) -> Any:
    """Numpy scalars and arrays, tuples and paths as plain JSON values (NaN as null)."""
    if isinstance(value, Mapping):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return to_jsonable(value.tolist())
    if isinstance(value, np.generic):
        return to_jsonable(value.item())
    if isinstance(value, float) and not np.isfinite(value):
        return None
    if isinstance(value, Path):
        return str(value)
    return value


def atomic_write_json(path: str | Path, data: Any) -> Path:
    """Atomically write ``data`` as indented JSON."""
    return atomic_write_text(path, json.dumps(to_jsonable(data), indent=2, sort_keys=False)
                             + "\n")


def atomic_save_npz(path: str | Path, arrays: Mapping[str, Any]) -> Path:
    """Atomically write the arrays to an uncompressed ``.npz`` file (no object arrays)."""
    path = Path(path)
    arrays = {k: np.asarray(v) for k, v in arrays.items()}
    for name, value in arrays.items():
        if value.dtype == object:
            raise TypeError(f"{name}: object arrays would need pickles; not stored")
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    return atomic_write_bytes(path, buffer.getvalue())


def load_npz(path: str | Path) -> dict[str, np.ndarray]:
    """All arrays of an ``.npz`` file, loaded into memory (no pickles)."""
    with np.load(Path(path), allow_pickle=False) as data:
        return {name: data[name] for name in data.files}


def rng_state(rng: np.random.Generator) -> np.ndarray:
    """The generator's state as a 0-d string array (JSON), for an ``.npz`` checkpoint."""
    return np.array(json.dumps(rng.bit_generator.state))


def restore_rng(state: np.ndarray) -> np.random.Generator:
    """A PCG64 generator in the state saved by :func:`rng_state`."""
    rng = np.random.default_rng()
    rng.bit_generator.state = json.loads(str(state))
    return rng


class RunDir:
    """One experiment run on disk.

    Parameters
    ----------
    path : path
        An existing run directory (use :meth:`create` for a new one).
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)

    @classmethod
    def create(cls, out: str | Path, name: str) -> "RunDir":
        """A fresh directory ``out/<name>-<YYYYmmdd-HHMMSS>-<id>``; never an old one."""
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
        while True:
            path = out / f"{name}-{stamp}-{secrets.token_hex(3)}"
            try:
                path.mkdir()
                return cls(path)
            except FileExistsError:  # pragma: no cover - a 24-bit collision
                continue

    # ---- files ------------------------------------------------------------------
    def file(self, *parts: str) -> Path:
        """A path inside the run directory."""
        return self.path.joinpath(*parts)

    def write_json(self, name: str, data: Any) -> Path:
        """Atomically write ``name`` (JSON)."""
        return atomic_write_json(self.file(name), data)

    def read_json(self, name: str) -> Any:
        """Read ``name`` (JSON)."""
        return json.loads(self.file(name).read_text(encoding="utf-8"))

    @property
    def meta(self) -> dict[str, Any]:
        """The contents of ``meta.json``."""
        return self.read_json("meta.json")

    def update_meta(self, **values: Any) -> None:
        """Merge ``values`` into ``meta.json``."""
        meta = self.meta if self.file("meta.json").exists() else {}
        meta.update(values)
        self.write_json("meta.json", meta)

    # ---- setup, units, checkpoints ------------------------------------------------
    def setup_path(self, seed: int) -> Path:
        """Where the learning setup of ``seed`` lives."""
        return self.file("setup", f"seed{seed}.npz")

    def unit_path(self, key: str) -> Path:
        """Where a finished unit's metrics live."""
        return self.file("units", f"{key}.npz")

    def checkpoint_path(self, key: str) -> Path:
        """Where a unit's checkpoint lives."""
        return self.file("checkpoints", f"{key}.npz")

    def unit_done(self, key: str) -> bool:
        """Whether the unit finished."""
        return self.unit_path(key).exists()

    def save_unit(self, key: str, arrays: Mapping[str, Any]) -> Path:
        """Write a finished unit's metrics and drop its checkpoint."""
        path = atomic_save_npz(self.unit_path(key), arrays)
        self.checkpoint_path(key).unlink(missing_ok=True)
        return path

    def load_unit(self, key: str) -> dict[str, np.ndarray]:
        """A finished unit's metrics."""
        return load_npz(self.unit_path(key))

    def save_checkpoint(self, key: str, metrics: Mapping[str, Any], completed: int,
                        rng: np.random.Generator) -> Path:
        """Write a unit's checkpoint: its metrics so far, the number of completed
        iterations and the state of its random generator."""
        return atomic_save_npz(self.checkpoint_path(key), {
            **metrics, "completed": completed, "rng": rng_state(rng)})

    def resume_unit(self, key: str, metrics: dict[str, np.ndarray], seed: Sequence[int]
                    ) -> tuple[int, np.random.Generator, dict[str, np.ndarray]]:
        """Where a unit starts: ``(completed, rng, metrics)`` from its checkpoint, or
        ``(0, default_rng(seed), metrics)`` (the given empty metrics) without one.

        Parameters
        ----------
        key : str
        metrics : dict of ndarray
            The unit's empty metrics; their names select what is read back.
        seed : sequence of int
            Seed words of the unit's generator when it starts afresh.

        A metric that the checkpoint lacks (written before the metric existed) keeps its
        given empty value.
        """
        path = self.checkpoint_path(key)
        if not path.exists():
            return 0, np.random.default_rng(list(seed)), metrics
        checkpoint = load_npz(path)
        return (int(checkpoint["completed"]), restore_rng(checkpoint["rng"]),
                {name: checkpoint[name].copy() if name in checkpoint else value
                 for name, value in metrics.items()})


def expand_sweeps(paths: Iterable[str | Path]) -> list[RunDir]:
    """The run directories at ``paths``, each sweep replaced by its children (in order).

    Raises
    ------
    FileNotFoundError
        A path holds no ``meta.json`` (it is not a run or sweep directory).
    """
    runs = []
    for path in paths:
        run = RunDir(path)
        if run.meta["experiment"] == "sweep":
            runs += [RunDir(run.file(child)) for child in run.meta["children"]]
        else:
            runs.append(run)
    return runs
