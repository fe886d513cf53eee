"""Resolve ``safempc.models`` and ``safempc.solvers`` in a source checkout.

An installed safempc holds its two leaf packages inside its own directory
(``pyproject.toml`` maps the repository's ``models/`` and ``solvers/`` folders to
``safempc.models`` and ``safempc.solvers``). A source checkout keeps them beside
``safempc/`` at the repository root, so that ``python -m safempc``, ``python -m pytest``
or ``python -m experiments`` run from the root import the working tree, and the
``safempc/`` folder found there has no ``models/`` inside it.

:func:`install` adds a finder for exactly those two names that loads them from the
root's folders; their submodules then resolve through the package's ``__path__`` as
usual. It does nothing in an installed copy (the subpackages sit next to this file)
and nothing in a directory that is not a safempc checkout.
"""

from __future__ import annotations

import importlib.abc
import importlib.machinery
import importlib.util
import sys
from pathlib import Path
from types import ModuleType

LEAVES = ("models", "solvers")


class _CheckoutLeafFinder(importlib.abc.MetaPathFinder):
    """Finds ``safempc.<leaf>`` in ``<root>/<leaf>/__init__.py`` for the two leaves."""

    def __init__(self, root: Path) -> None:
        self.root = root

    def find_spec(self, fullname: str, path: object = None,
                  target: ModuleType | None = None) -> importlib.machinery.ModuleSpec | None:
        prefix, _, leaf = fullname.partition(".")
        if prefix != "safempc" or leaf not in LEAVES:
            return None
        folder = self.root / leaf
        return importlib.util.spec_from_file_location(
            fullname, folder / "__init__.py", submodule_search_locations=[str(folder)])


def checkout_root(package_dir: Path) -> Path | None:
    """The repository root when ``package_dir`` is the ``safempc/`` folder of a checkout.

    Parameters
    ----------
    package_dir : Path
        The directory of the imported ``safempc`` package.

    Returns
    -------
    Path or None
        The root holding ``pyproject.toml``, ``models/`` and ``solvers/``, or None for an
        installed copy (its leaves are inside ``package_dir``) or any other layout.
    """
    if any((package_dir / leaf / "__init__.py").is_file() for leaf in LEAVES):
        return None
    root = package_dir.parent
    if not (root / "pyproject.toml").is_file():
        return None
    if not all((root / leaf / "__init__.py").is_file() for leaf in LEAVES):
        return None
    return root


def install(package_dir: Path) -> None:
    """Add the checkout finder once, when ``package_dir`` is a checkout's ``safempc/``."""
    root = checkout_root(package_dir)
    if root is None:
        return
    if any(isinstance(f, _CheckoutLeafFinder) for f in sys.meta_path):
        return
    sys.meta_path.insert(0, _CheckoutLeafFinder(root))
