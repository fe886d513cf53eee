"""Progress bars of the units of one invocation, and the ``--stop-after`` interruption."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from tqdm import tqdm

__all__ = ["Interrupted", "Progress"]


class Interrupted(Exception):
    """Raised by :class:`Progress` when ``stop_after`` iterations were completed."""


@dataclass
class Progress:
    """Progress bar and interruption hook of the units of one invocation.

    Parameters
    ----------
    quiet : bool
        No bars.
    stop_after : int, optional
        Raise :class:`Interrupted` once this many iterations (over all units of this
        invocation) are completed and checkpointed: the state on disk is then exactly
        the one a kill right after that checkpoint leaves (used to test ``--resume``).
    """

    quiet: bool = False
    stop_after: int | None = None
    completed: int = 0
    _bar: Any = field(default=None, repr=False)

    def start(self, total: int, initial: int, description: str) -> None:
        """Open the bar of one unit."""
        self.close()
        self._bar = tqdm(total=total, initial=initial, desc=description, leave=False,
                         disable=self.quiet, dynamic_ncols=True)

    def tick(self, **metrics: float) -> None:
        """One iteration completed (and checkpointed); show the running metrics."""
        self.completed += 1
        if self._bar is not None:
            self._bar.set_postfix({k: f"{v:.3g}" for k, v in metrics.items()}, refresh=False)
            self._bar.update(1)
        if self.stop_after is not None and self.completed >= self.stop_after:
            self.close()
            raise Interrupted(f"stopped after {self.completed} iterations")

    def close(self) -> None:
        """Close the current bar."""
        if self._bar is not None:
            self._bar.close()
            self._bar = None
