"""The ``python -m safempc`` demo: a short run prints its summary and writes its plot."""

from __future__ import annotations

from pathlib import Path

import matplotlib

from safempc import demo

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def test_a_short_demo_prints_its_summary_and_writes_a_plot(tmp_path: Path, capsys,
                                                           monkeypatch) -> None:
    """Four steps at T = 2: the summary counts them, nothing is violated, and in both
    panels of the plot the legend sits above every drawn point."""
    figures = []
    monkeypatch.setattr(plt, "close", figures.append)   # keep the figure to inspect it
    path = tmp_path / "demo.png"
    assert demo.main(["--horizon", "2", "--steps", "4", "--plot", str(path)]) == 0
    out = capsys.readouterr().out
    assert out.startswith("SafeMPC on the inverted pendulum: T = 2, 4 steps, seed 0")
    assert "constraint violations  0" in out
    assert f"plot                   {path}" in out
    assert path.stat().st_size > 1000
    (fig,) = figures
    fig.canvas.draw()
    for ax in fig.axes:
        points = [line.get_xydata() for line in ax.get_lines()]
        top = max(ax.transData.transform(xy)[:, 1].max() for xy in points if len(xy))
        assert ax.get_legend().get_window_extent().y0 > top, ax.get_title()
    monkeypatch.undo()
    plt.close(fig)


def test_the_demo_takes_the_backend_by_name(tmp_path: Path, capsys) -> None:
    """--solver reaches the controller (one RTI iteration per step) and the summary names
    it; an unknown name is refused by the parser."""
    path = tmp_path / "demo.png"
    assert demo.main(["--horizon", "2", "--steps", "3", "--solver", "rti",
                      "--plot", str(path)]) == 0
    out = capsys.readouterr().out
    assert "seed 0, solver rti" in out and "solver iterations      median 1" in out
    result = demo.run_demo(horizon=2, n_steps=2, solver="sqp", n_hyper=20)
    assert result.controller.config.backend == "sqp"
    try:
        demo.main(["--solver", "osqp"])
    except SystemExit as error:
        assert error.code == 2
    else:
        raise AssertionError("an unknown backend was accepted")
    assert "invalid choice: 'osqp'" in capsys.readouterr().err
