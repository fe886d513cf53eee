"""Run directories: fresh names, atomic writes, generator state."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from experiments.results import (RunDir, atomic_save_npz, atomic_write_text, load_npz,
                                 restore_rng, rng_state)


def test_run_dirs_are_fresh(tmp_path: Path) -> None:
    a, b = RunDir.create(tmp_path, "static"), RunDir.create(tmp_path, "static")
    assert a.path != b.path and a.path.is_dir() and b.path.is_dir()
    assert a.path.name.startswith("static-")


def test_atomic_writes_leave_no_temporary_files(tmp_path: Path) -> None:
    atomic_write_text(tmp_path / "a.txt", "one")
    atomic_write_text(tmp_path / "a.txt", "two")
    atomic_save_npz(tmp_path / "m.npz", {"x": np.arange(3)})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.txt", "m.npz"]
    assert (tmp_path / "a.txt").read_text() == "two"
    np.testing.assert_array_equal(load_npz(tmp_path / "m.npz")["x"], np.arange(3))


def test_failed_write_keeps_the_old_file(tmp_path: Path, monkeypatch) -> None:
    atomic_save_npz(tmp_path / "m.npz", {"x": np.arange(3)})

    def killed(file, **arrays):  # writes half a file, then dies
        file.write(b"PK half")
        raise KeyboardInterrupt

    def killed_on_disk(fd):  # the bytes are in the temporary file, then the process dies
        raise KeyboardInterrupt

    for module, name, fake in ((np, "savez", killed), (os, "fsync", killed_on_disk)):
        monkeypatch.setattr(module, name, fake)
        with pytest.raises(KeyboardInterrupt):
            atomic_save_npz(tmp_path / "m.npz", {"x": np.arange(5)})
        monkeypatch.undo()
        np.testing.assert_array_equal(load_npz(tmp_path / "m.npz")["x"], np.arange(3))
        assert [p.name for p in tmp_path.iterdir()] == ["m.npz"]


def test_rng_state_round_trip() -> None:
    rng = np.random.default_rng(3)
    rng.random(5)
    copy = restore_rng(rng_state(rng))
    np.testing.assert_array_equal(copy.random(4), rng.random(4))


def test_a_unit_resumes_where_its_checkpoint_left_it(tmp_path: Path) -> None:
    run = RunDir.create(tmp_path, "r")
    empty = {"cost": np.full(3, np.nan), "n": np.zeros(3, np.int64)}
    start, rng, m = run.resume_unit("u", empty, [7, 1])
    assert start == 0 and m is empty
    np.testing.assert_array_equal(rng.random(2), np.random.default_rng([7, 1]).random(2))
    m["cost"][0], m["n"][0] = 1.5, 4
    run.save_checkpoint("u", m, 1, rng)
    expected = rng.random(3)
    start, rng, m = run.resume_unit("u", {"cost": np.full(3, np.nan), "n": np.zeros(3, np.int64)},
                                    [7, 1])
    assert start == 1 and m["cost"][0] == 1.5 and m["n"][0] == 4 and np.isnan(m["cost"][1])
    np.testing.assert_array_equal(rng.random(3), expected)
    run.save_unit("u", m)   # a finished unit drops its checkpoint
    assert run.resume_unit("u", empty, [7, 1])[0] == 0



def test_status_merges_the_markdown_rows_of_several_cartpole_runs(tmp_path, capsys, cli,
                                                                  quick_run) -> None:
    """One run with T = 2 and one with T = 1 and cautious MPC: the merged table holds each
    run's own rows, SafeMPC by T first; the same controller in two runs, a run of another
    experiment or --merge without --markdown are errors."""
    from experiments.cli import main

    first = cli(["cartpole", "--quick", "--set", "cautious_horizons="], tmp_path / "a")
    second = cli(["cartpole", "--quick", "--set", "horizons=1"], tmp_path / "b")
    capsys.readouterr()   # the runs' own output
    tables = []
    for run in (first, second):
        assert main(["status", "--markdown", str(run)]) == 0
        tables.append(capsys.readouterr().out.strip().splitlines())
    assert main(["status", "--markdown", "--merge", str(first), str(second)]) == 0
    merged = capsys.readouterr().out.strip().splitlines()
    assert merged[:2] == tables[0][:2] and len(merged) == 2 + 3
    assert merged[2:] == [tables[1][2], tables[0][2], tables[1][3]]
    assert merged[2].startswith("| SafeMPC T = 1, H = 0 |")
    assert merged[4].startswith("| cautious MPC, horizon 5 |")
    for argv, message in ((["--markdown", "--merge", str(first), str(first)],
                           "is finished in both"),
                          (["--markdown", "--merge", str(first), str(quick_run("dynamic"))],
                           "--merge takes cart-pole runs"),
                          (["--merge", str(first)], "--merge goes with --markdown")):
        assert main(["status", *argv]) == 2
        assert message in capsys.readouterr().err
