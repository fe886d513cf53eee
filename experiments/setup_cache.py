"""Per-seed learning setups shared by the runs of a sweep whose settings do not touch them.

Preparing a seed's setup (:meth:`safempc.SetupRecipe.prepare`, through
:func:`experiments.learning.prepare_setup`: a hyperparameter fit and a Lipschitz estimate)
takes seconds to minutes, and a sweep over, say, ``beta`` would prepare the same setups
once per grid point. :class:`SetupCache` prepares each setup once and hands it to every
later run whose configuration agrees on every field that preparing it READ. The fields are
not listed by hand: the cache records which attributes ``prepare_seed`` actually reads, so
a field added to the setup later cannot be forgotten. This is exact because
``prepare_seed`` is a deterministic function of the seed and the fields it reads: with the
same values it takes the same path, reads the same fields and returns the same arrays. It
asks one thing of ``prepare_seed``: that it read the configuration through plain attribute
access only. The recording view is not the configuration's class, so ``isinstance``,
``type``, ``dataclasses.is_dataclass`` or ``==`` on it would differ from the real
configuration (``dataclasses.replace`` and ``asdict`` fail loudly on it).
"""

from __future__ import annotations

from types import ModuleType
from typing import Any

import numpy as np

__all__ = ["SetupCache"]


class _ReadRecorder:
    """A read-only view of a configuration that records the fields read through it."""

    def __init__(self, config: Any) -> None:
        object.__setattr__(self, "_config", config)
        object.__setattr__(self, "read", {})

    def __getattr__(self, name: str) -> Any:
        value = getattr(self._config, name)
        self.read[name] = value
        return value

    def __setattr__(self, name: str, value: Any) -> None:
        raise AttributeError("a configuration is read-only")


class SetupCache:
    """Setups prepared in this process, each with the configuration fields it read.

    Attributes
    ----------
    n_prepared : int
        Setups actually prepared (the rest were reused).
    """

    def __init__(self) -> None:
        self._entries: list[tuple[str, int, dict[str, Any], dict[str, np.ndarray]]] = []
        self.n_prepared = 0

    def setup(self, module: ModuleType, config: Any, seed: int) -> dict[str, np.ndarray]:
        """``module.prepare_seed(config, seed)``, or an earlier result that used the same
        values of every field it read.

        Parameters
        ----------
        module : module
            The experiment module (``prepare_seed(config, seed)``).
        config : frozen dataclass
            The run's configuration.
        seed : int

        Returns
        -------
        dict of ndarray
            The setup; callers must not modify the arrays (they may be shared).
        """
        for name, cached_seed, read, setup in self._entries:
            if (name == module.__name__ and cached_seed == seed
                    and all(_same(getattr(config, key), value) for key, value in read.items())):
                return setup
        recorder = _ReadRecorder(config)
        setup = module.prepare_seed(recorder, seed)
        self.n_prepared += 1
        self._entries.append((module.__name__, seed, dict(recorder.read), setup))
        return setup


def _same(a: Any, b: Any) -> bool:
    """Equal values of the same type, element by element, bit for bit for floats
    (``-0.0`` is not ``0.0``, ``1`` is not ``1.0``, also inside tuples)."""
    return _fingerprint(a) == _fingerprint(b)


def _fingerprint(value: Any) -> Any:
    if isinstance(value, (tuple, list)):
        return type(value).__name__, tuple(_fingerprint(v) for v in value)
    return type(value).__name__, repr(value)
