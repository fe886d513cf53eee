"""What is installed lives under the one name ``safempc`` (DESIGN 3).

A user's own ``models/`` or ``solvers/`` folder (most ML projects have one) must not
shadow ours, a source checkout must import its working tree, and the wheel must hold
nothing at top level but ``safempc``.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

from safempc import _checkout

ROOT = Path(__file__).resolve().parents[1]


def _run(code: str, cwd: Path, pythonpath: str | None = None) -> subprocess.CompletedProcess:
    env = {"PATH": "/usr/bin:/bin"}
    if pythonpath is not None:
        env["PYTHONPATH"] = pythonpath
    return subprocess.run([sys.executable, "-c", code], cwd=cwd, env=env, text=True,
                          capture_output=True, timeout=300)


def _user_project(tmp_path: Path) -> Path:
    """A folder with the generic package names a user's project has."""
    for name in ("models", "solvers"):
        folder = tmp_path / name
        folder.mkdir(parents=True)
        (folder / "__init__.py").write_text("raise ImportError('the user folder was imported')\n")
        (folder / "cartpole.py").write_text("USER = True\n")
    return tmp_path


def test_a_users_models_and_solvers_folders_do_not_shadow_ours(tmp_path: Path) -> None:
    project = _user_project(tmp_path)
    # The user's folder is first on sys.path (the script's directory); the checkout second.
    result = _run("import safempc as sm, safempc.models.cartpole as c, safempc.solvers as s;"
                  "print(c.__file__); print(s.__file__); print(sm.CartPole.__module__)",
                  cwd=project, pythonpath=f"{project}:{ROOT}")
    assert result.returncode == 0, result.stderr
    lines = result.stdout.split()
    assert Path(lines[0]) == ROOT / "models" / "cartpole.py"
    assert Path(lines[1]) == ROOT / "solvers" / "__init__.py"
    assert lines[2] == "safempc.models.cartpole"


def test_a_checkout_imports_its_working_tree(tmp_path: Path) -> None:
    # ... and `import safempc` needs none of the optional extras (gymnasium: safempc.envs)
    result = _run("import safempc.models.gp as g, safempc.solvers.ipopt as i, sys;"
                  "print(g.__file__); print(i.__file__); print('gymnasium' in sys.modules)",
                  cwd=ROOT, pythonpath=str(ROOT))
    assert result.returncode == 0, result.stderr
    lines = result.stdout.split()
    assert [Path(p) for p in lines[:2]] == [ROOT / "models" / "gp.py",
                                            ROOT / "solvers" / "ipopt.py"]
    assert lines[2] == "False"


def test_the_checkout_finder_stays_out_of_an_installed_copy(tmp_path: Path) -> None:
    installed = tmp_path / "safempc"
    (installed / "models").mkdir(parents=True)
    (installed / "models" / "__init__.py").write_text("")
    (tmp_path / "pyproject.toml").write_text("")
    assert _checkout.checkout_root(installed) is None
    assert _checkout.checkout_root(tmp_path / "elsewhere") is None
    assert _checkout.checkout_root(ROOT / "safempc") == ROOT


def test_the_wheel_holds_nothing_generic_at_top_level(tmp_path: Path) -> None:
    # Built from a copy: setuptools leaves a build/ folder in the source tree it builds.
    source = tmp_path / "source"
    source.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, source / name)
    for name in ("safempc", "models", "solvers"):
        shutil.copytree(ROOT / name, source / name,
                        ignore=shutil.ignore_patterns("__pycache__"))
    build = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps",
                            "--no-build-isolation", "--quiet", "-w", str(tmp_path), str(source)],
                           capture_output=True, text=True, timeout=600)
    assert build.returncode == 0, build.stderr
    (wheel,) = tmp_path.glob("safempc-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    top = {name.split("/")[0] for name in names}
    assert {t for t in top if not t.endswith(".dist-info")} == {"safempc"}
    for module in ("safempc/models/cartpole.py", "safempc/solvers/ipopt.py",
                   "safempc/models/py.typed", "safempc/solvers/py.typed", "safempc/py.typed"):
        assert module in names
    # Installed from the wheel into a bare folder, a user's folders shadow nothing.
    site = tmp_path / "site"
    zipfile.ZipFile(wheel).extractall(site)
    project = _user_project(tmp_path / "project")
    result = _run("import safempc.models.cartpole as c, safempc.solvers as s;"
                  "print(c.__file__); print(s.__file__)", cwd=project,
                  pythonpath=f"{project}:{site}")
    assert result.returncode == 0, result.stderr
    assert all(Path(p).is_relative_to(site) for p in result.stdout.split())
