"""The README's Python quickstart runs verbatim, so it cannot rot."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

README = Path(__file__).resolve().parents[1] / "README.md"


def _quickstart() -> str:
    text = README.read_text()
    section = text.split("## Quickstart", 1)[1]
    blocks = re.findall(r"```python\n(.*?)```", section, flags=re.DOTALL)
    assert blocks, "the Quickstart section has no python block"
    return blocks[0]


def test_quickstart_runs(capsys) -> None:
    namespace: dict = {}
    exec(compile(_quickstart(), "README.md:quickstart", "exec"), namespace)
    controller = namespace["controller"]
    assert controller.n_builds == 1
    assert np.all(np.isfinite(namespace["x"]))
    printed = capsys.readouterr().out.split()
    assert printed[0] in ("plan", "shifted", "backup")


def test_readme_commands_match_ci() -> None:
    """The test command in the README is the one .ci/run executes."""
    text = README.read_text()
    command = re.search(r"&& (python -m pytest[^`\n]*)", text).group(1).strip()
    ci = (README.parent / ".ci" / "run").read_text()
    assert command in ci
    assert "pip install torch==2.13.0" in text and "torch==2.13.0" in ci
