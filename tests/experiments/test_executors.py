"""Sweeps on any executor: local processes and Dask give the same numbers, a sweep killed
with SIGKILL resumes without losing or repeating a finished unit, and a scheduler that
cannot be reached is an error within seconds that writes nothing."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import distributed
import numpy as np
import pytest

from experiments import static_exploration
from experiments.cli import main
from experiments.config import resolve
from experiments.executors import EXECUTORS, ExecutorError, open_backend
from experiments.results import RunDir, load_npz
from experiments.runner import _Coordinator
from experiments.unit_io import Checkpoint, UnitResult, UnitTask, run_task

ROOT = Path(__file__).resolve().parents[2]
#: A small static sweep: 3 grid points, one horizon and seed: 3 units of 150 iterations
#: (three units, so that two workers leave one for later; 150 iterations of two restarts,
#: so that a unit's checkpoint stays on disk for more than a second before its result
#: replaces it, also on a fast machine. With 10 iterations that window was about 30 ms,
#: and a CI machine finished the sweep before the kill test saw a checkpoint; with 80 it
#: was 1.1 s. The sweep's wall time is mostly its setup, about 10 s).
SWEEP = ["sweep", "static", "--quick", "--horizons", "1", "--seed", "0", "--iterations",
         "150", "--set", "restarts=2", "--set", "n_hyper=20", "--set", "hyper_iterations=5",
         "--set", "lipschitz_samples=20", "--grid", "beta=1.5,2,2.5"]
N_UNITS = 3
#: Metrics that measure wall time.
TIMING = ("solve_time",)


def _children(sweep: Path) -> list[Path]:
    return [sweep / name for name in json.loads((sweep / "meta.json").read_text())["children"]]


def _unit_files(sweep: Path) -> dict[str, Path]:
    return {f"{p.parent.parent.name[:9]}/{p.stem}": p for p in sweep.glob("*/units/*.npz")}


def _same_sweeps(a: Path, b: Path, same_metrics) -> None:
    """Bit-identical metrics of every child and every unit (timings aside)."""
    for child_a, child_b in zip(_children(a), _children(b), strict=True):
        same_metrics(child_a, child_b)
    units_a, units_b = _unit_files(a), _unit_files(b)
    assert units_a.keys() == units_b.keys() and len(units_a) == N_UNITS
    for key in units_a:
        ua, ub = load_npz(units_a[key]), load_npz(units_b[key])
        assert ua.keys() == ub.keys()
        for name in ua.keys() - set(TIMING):
            np.testing.assert_array_equal(ua[name], ub[name], err_msg=f"{key}/{name}")


def _invoked_units(sweep: Path) -> list[list[str]]:
    """Per recorded invocation, the units it ran, over all children."""
    children = _children(sweep)
    invocations = [json.loads((c / "meta.json").read_text())["invocations"] for c in children]
    return [[f"{child.name[:9]}/{key}" for child, inv in zip(children, invocations)
             for key in inv[i]["units"]] for i in range(len(invocations[0]))]


def _resumed_from(sweep: Path) -> dict[str, int]:
    """The units that continued from a checkpoint, over all invocations and children."""
    return {f"{child.name[:9]}/{key}": completed for child in _children(sweep)
            for invocation in json.loads((child / "meta.json").read_text())["invocations"]
            for key, completed in invocation["resumed"].items()}


@pytest.fixture(scope="module")
def cluster() -> distributed.LocalCluster:
    """A Dask LocalCluster started by the test: two single-threaded worker processes."""
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster:
        yield cluster


@pytest.fixture(scope="module")
def local_sweep(tmp_path_factory: pytest.TempPathFactory, cli) -> Path:
    """The sweep on two local worker processes (the default executor)."""
    return cli([*SWEEP, "--workers", "2"], tmp_path_factory.mktemp("local"))


def test_a_dask_cluster_gives_the_numbers_of_local_processes(local_sweep, cli, same_metrics,
                                                             tmp_path) -> None:
    """The sweep on a LocalCluster that the test starts (``--executor dask``, two
    single-threaded worker processes) equals the local processes' sweep bit for bit; each
    unit ran once."""
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster:
        sweep = cli([*SWEEP, "--executor", "dask", "--address",
                         cluster.scheduler_address], tmp_path)
    _same_sweeps(local_sweep, sweep, same_metrics)
    for runs in (_invoked_units(local_sweep), _invoked_units(sweep)):
        assert len(runs) == 1 and sorted(runs[0]) == sorted(_unit_files(sweep))
    assert _resumed_from(sweep) == {}
    assert json.loads((sweep / "meta.json").read_text())["status"] == "complete"


def test_a_sweep_killed_half_way_resumes_without_losing_or_repeating_a_unit(
        local_sweep, same_metrics, tmp_path) -> None:
    """The sweep runs in a subprocess on two local workers and is killed (SIGKILL to its
    process group, workers included) once a unit is written and another has a
    checkpoint. Resumed on a Dask LocalCluster that the command starts (``--executor
    dask-local``: the executor is no part of a run), it runs only the other units, the
    checkpointed one from its checkpoint, leaves the finished unit files untouched and
    ends with the uninterrupted sweep's numbers."""
    out = tmp_path / "out"
    command = [sys.executable, "-m", "experiments", *SWEEP, "--workers", "2",
               "--out", str(out), "--quiet"]
    process = subprocess.Popen(command, cwd=ROOT, start_new_session=True,
                               stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 300
    try:
        while time.monotonic() < deadline and process.poll() is None:
            if (next(out.glob("*/*/units/*.npz"), None) is not None
                    and next(out.glob("*/*/checkpoints/*.npz"), None) is not None):
                break
            time.sleep(0.02)
        assert process.poll() is None, "the sweep ended before it was killed"
    finally:
        os.killpg(process.pid, signal.SIGKILL)
        process.wait(timeout=30)
    (sweep,) = out.iterdir()
    before = {key: (p.stat().st_ino, p.stat().st_mtime_ns)
              for key, p in _unit_files(sweep).items()}
    checkpointed = {f"{p.parent.parent.name[:9]}/{p.stem}": int(load_npz(p)["completed"])
                    for p in sweep.glob("*/checkpoints/*.npz")}
    for key in before:   # a kill between a result and dropping its checkpoint
        checkpointed.pop(key, None)
    assert 1 <= len(before) < N_UNITS and checkpointed
    assert min(checkpointed.values()) >= 1

    assert main(["sweep", "static", "--resume", str(sweep), "--executor", "dask-local",
                 "--workers", "1", "--quiet"]) == 0
    after = _unit_files(sweep)
    assert len(after) == N_UNITS
    assert {key: (after[key].stat().st_ino, after[key].stat().st_mtime_ns)
            for key in before} == before           # no finished unit written again
    # The killed invocation recorded nothing (SIGKILL); the resumed one ran the rest.
    (resumed,) = _invoked_units(sweep)
    assert sorted(resumed) == sorted(after.keys() - before.keys())
    assert _resumed_from(sweep) == checkpointed   # not from their start
    assert not list(sweep.glob("*/checkpoints/*.npz"))
    _same_sweeps(local_sweep, sweep, same_metrics)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_an_unreachable_scheduler_is_an_error_within_seconds_that_writes_nothing(
        local_sweep, tmp_path, capsys) -> None:
    address = f"127.0.0.1:{_free_port()}"   # nothing listens there
    out = tmp_path / "out"
    start = time.monotonic()
    code = main([*SWEEP, "--executor", "dask", "--address", address, "--connect-timeout",
                 "2", "--out", str(out), "--quiet"])
    seconds = time.monotonic() - start
    err = capsys.readouterr().err
    assert code == 2 and seconds < 10, (code, seconds)
    assert "cannot reach the Dask scheduler" in err and address in err
    assert not out.exists()
    # Resuming through it leaves the sweep as it was.
    files = {p: p.read_bytes() for p in local_sweep.rglob("*.json")}
    assert main(["sweep", "static", "--resume", str(local_sweep), "--executor", "dask",
                 "--address", address, "--connect-timeout", "1", "--quiet"]) == 2
    assert {p: p.read_bytes() for p in local_sweep.rglob("*.json")} == files


def test_unknown_executors_and_misplaced_options_list_what_is_valid(tmp_path, capsys
                                                                   ) -> None:
    with pytest.raises(SystemExit) as stop:
        main([*SWEEP, "--executor", "spark", "--out", str(tmp_path)])
    assert stop.value.code == 2
    err = capsys.readouterr().err
    assert "invalid choice: 'spark'" in err and all(f"'{n}'" in err for n in EXECUTORS)
    with pytest.raises(ExecutorError, match="local, dask, dask-local"):
        with open_backend("spark"):
            pass
    with pytest.raises(ExecutorError, match="--address is needed"):
        with open_backend("dask"):
            pass
    assert main([*SWEEP, "--address", "127.0.0.1:1", "--out", str(tmp_path)]) == 2
    assert "--address belongs to --executor dask" in capsys.readouterr().err
    assert main([*SWEEP, "--executor", "dask", "--address", "nonsense", "--out",
                 str(tmp_path)]) == 2
    assert "'nonsense' is no Dask scheduler address" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())


def test_experiments_import_without_dask() -> None:
    """Dask is optional: with it made unimportable the runner imports, and a Dask
    executor says which extra to install."""
    code = ("import sys\n"
            "sys.modules['dask'] = sys.modules['distributed'] = None\n"
            "import experiments.cli, experiments.runner\n"
            "from experiments.executors import ExecutorError, open_backend\n"
            "try:\n"
            "    with open_backend('dask-local', workers=1):\n"
            "        pass\n"
            "except ExecutorError as error:\n"
            "    print(error)\n")
    result = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True,
                            text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert "needs Dask: pip install -e '.[dask]'" in result.stdout


def test_the_coordinator_writes_no_late_or_stale_checkpoint(tmp_path) -> None:
    """A queue gives no order against a unit's result: a checkpoint that arrives after
    the unit finished, or one older than the checkpoint on disk, is not written."""
    run = RunDir(tmp_path)
    coordinator = _Coordinator([run])

    def checkpoint(completed: int) -> Checkpoint:
        return Checkpoint(str(run.path), "u", {"completed": np.array(completed),
                                               "x": np.full(3, completed)})

    coordinator.put(checkpoint(2))
    coordinator.put(checkpoint(1))
    assert int(load_npz(run.checkpoint_path("u"))["x"][0]) == 2
    coordinator.finish(UnitResult(str(run.path), "u", {"x": np.ones(3)},
                                  {"records/u.npz": {"y": np.zeros(2)}}))
    assert not run.checkpoint_path("u").exists()
    coordinator.put(checkpoint(3))
    assert not run.checkpoint_path("u").exists()
    assert load_npz(run.file("records", "u.npz"))["y"].shape == (2,)
    assert coordinator.finished == {str(run.path): ["u"]}


class _Collect(list):
    """A channel that keeps what it is sent."""

    def put(self, message: Checkpoint) -> None:
        self.append(message)


def test_a_unit_task_writes_no_file_and_sends_each_checkpoint(tmp_path, monkeypatch
                                                              ) -> None:
    """A unit run as a task (as on a worker) touches no file: its checkpoints go to the
    channel, one per iteration, and its metrics come back as the result; from a sent
    checkpoint it continues to the same metrics."""
    config = resolve(static_exploration.Config, static_exploration.QUICK, None,
                     [("horizons", "1"), ("seeds", "0"), ("iterations", "3"),
                      ("restarts", "1"), ("n_hyper", "20"), ("hyper_iterations", "5"),
                      ("lipschitz_samples", "20")])
    unit = static_exploration.units(config)[0]
    task = UnitTask(str(tmp_path / "elsewhere"), "static", config, unit,
                    static_exploration.prepare_seed(config, 0))
    monkeypatch.chdir(tmp_path)
    channel = _Collect()
    result = run_task(task, channel)
    assert not list(tmp_path.iterdir())
    assert [m.completed for m in channel] == [1, 2, 3]
    assert result.key == unit["key"] and result.started == 0 and not result.files
    resumed = run_task(replace(task, checkpoint=channel[0].arrays), _Collect())
    assert resumed.started == 1
    for name in result.arrays.keys() - {"solve_time"}:
        np.testing.assert_array_equal(resumed.arrays[name], result.arrays[name],
                                      err_msg=name)
