"""The demo: a closed-loop SafeMPC run on the inverted pendulum, with a summary and a plot.

Run it as ``python -m safempc`` (``--help`` lists the options). It starts the true
pendulum (with process noise) at rest inside the safe set, learns the model error with a
GP from 25 transitions of the backup controller, then lets SafeMPC explore for
``--steps`` steps with the exploration objective, updating the GP after every step. Its
tube takes the GP's guaranteed constants (:class:`safempc.GuaranteedResidual`), so beside
the safe set's its premises are that the GP's confidence intervals hold and that the
pendulum's process noise stays small: the tube bounds the noise-free dynamics.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from safempc.models.guaranteed_residual import GuaranteedResidual
from safempc.models.pendulum import InvertedPendulum
from safempc.backup import LQRBackup
from safempc.config import SafeMPCConfig
from safempc.solvers.backends import BACKENDS
from safempc.controller import SafeMPC
from safempc.recipe import SetupRecipe
from safempc.simulation import SimulationRecord, simulate

__all__ = ["DemoResult", "run_demo", "main"]


@dataclass(frozen=True)
class DemoResult:
    """The outcome of :func:`run_demo`."""

    record: SimulationRecord
    controller: SafeMPC
    information_gain: tuple[float, float]
    wall_time: float


def run_demo(horizon: int = 3, n_steps: int = 100, seed: int = 0, n_initial: int = 25,
             beta: float = 2.0, n_hyper: int = 200, solver: str = "ipopt") -> DemoResult:
    """Run the demo and return its record.

    Parameters
    ----------
    horizon : int, default 3
        Safety horizon T.
    n_steps : int, default 100
    seed : int, default 0
    n_initial : int, default 25
        Transitions gathered under the backup before SafeMPC starts.
    beta : float, default 2.0
    n_hyper : int, default 200
        Random transitions for the one-off hyperparameter fit.
    solver : {"ipopt", "sqp", "rti"}, default "ipopt"
        The NLP backend (``SafeMPCConfig.solver``).

    The tube bounds the noise-free dynamics: the plant's process noise enters through the
    GP's observation noise but is not added to the tube (pass ``noise_shape`` in the
    configuration to bound it too).
    """
    start = time.perf_counter()
    rng = np.random.default_rng(seed)
    plant = InvertedPendulum()
    prior = plant.prior()
    backup = LQRBackup.for_plant(plant)

    # The learning setup (safempc.recipe, the plant's defaults): hyperparameters fitted
    # once on random transitions of the region the tubes can reach and then kept fixed
    # (as in the method's experiments); the backup's transitions from small random states
    # near the origin, its inputs dithered by +-30 % of the input range (without the
    # dither no T = 5 tube fits into the safe set). All drawn from ``rng``, in that
    # order. The tube's constants are the GP's guaranteed ones, from the kernel and the
    # data (no sampling; recomputed as data arrive), not the recipe's sampled estimate
    # (``learned.lipschitz``).
    recipe = SetupRecipe.for_plant(plant, n_hyper=n_hyper, n_initial=n_initial)
    learned = recipe.prepare(plant, rng, backup=backup)
    gp = learned.gp
    model = GuaranteedResidual(gp)
    gain_before = gp.information_gain()
    config = SafeMPCConfig.for_plant(plant, horizon=horizon, lipschitz=model.terms(),
                                     beta=beta, objective="exploration", solver=solver)
    controller = SafeMPC(config, prior, model, backup)
    record = simulate(plant, controller, np.zeros(plant.n_x), n_steps, learn=True, rng=rng,
                      metadata={"horizon": horizon, "seed": seed, "beta": beta,
                                "solver": config.backend})
    return DemoResult(record=record, controller=controller,
                      information_gain=(gain_before, gp.information_gain()),
                      wall_time=time.perf_counter() - start)


def summary(result: DemoResult) -> str:
    """A few lines describing a demo run."""
    record = result.record
    times = record.solve_times * 1e3
    counts = record.source_counts()
    lines = [
        f"SafeMPC on the inverted pendulum: T = {record.metadata['horizon']}, "
        f"{record.n_steps} steps, seed {record.metadata['seed']}, "
        f"solver {record.metadata.get('solver', 'ipopt')}",
        f"  new feasible plan      {np.mean(record.feasible):6.1%} of steps",
        "  inputs applied         " + ", ".join(f"{k} {v}" for k, v in sorted(counts.items())),
        f"  solve time [ms]        median {np.median(times):.1f}, "
        f"p90 {np.percentile(times, 90):.1f}, max {np.max(times):.1f}",
        f"  solver iterations      median {np.median(record.iterations):.0f}",
        f"  constraint violations  {record.n_violations}",
        f"  largest |theta| [deg]  {np.degrees(np.max(np.abs(record.states[:, 0]))):.1f}",
        f"  information gain       {result.information_gain[0]:.2f} -> "
        f"{result.information_gain[1]:.2f}",
        f"  wall time              {result.wall_time:.1f} s",
    ]
    return "\n".join(lines)


def plot(result: DemoResult, path: str | Path) -> Path:
    """Write the plot of the run to ``path``: the phase plane (the closed loop, the
    terminal set and the last plan's tube) and the inputs and angle over the steps."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from safempc.plotting import add_headroom, plot_polytope, plot_tube

    record, controller = result.record, result.controller
    fig, (ax_phase, ax_time) = plt.subplots(1, 2, figsize=(11, 4.8))
    ax_phase.plot(record.states[:, 0], record.states[:, 1], ".-", lw=0.7, ms=2.5,
                  color="0.6", label="closed loop", zorder=1)
    # The pendulum has no state constraints (X = R^2): the closed loop may leave X_safe,
    # which only every plan's last set must reach.
    plot_polytope(ax_phase, controller.config.safe_set, color="tab:green",
                  label=r"$X_{safe}$ (plans end here)")
    plan = controller.plan
    if plan is not None:   # the demo's tube is the config's default, the ellipsoid
        widest = max(float(np.sqrt(np.linalg.eigvalsh(Q[:2, :2]).max())) for Q in plan.shapes)
        artists = plot_tube(ax_phase, plan.centres.T, plan.shapes, x0=plan.x0,
                            color="tab:orange", alpha=0.55,
                            label=f"last plan (semi-axes <= {widest:.2g})")
        for artist in (artist for group in artists.values() for artist in group):
            artist.set_zorder(3)
    ax_phase.plot(*record.states[0, :2], "s", color="black", ms=5, label="start", zorder=4)
    ax_phase.plot(*record.states[-1, :2], "*", color="tab:red", ms=10, label="end",
                  zorder=4)
    ax_phase.set_xlabel(r"$\theta$ [rad]")
    ax_phase.set_ylabel(r"$\dot\theta$ [rad/s]")
    ax_phase.set_title("Phase plane (no state constraints; plans end in $X_{safe}$)",
                       fontsize=10)
    t = np.arange(record.n_steps)
    n_missed = np.count_nonzero(~record.feasible)
    ax_time.step(t, record.inputs[:, 0], where="post", label="torque u [N m]")
    ax_time.plot(t, record.states[:-1, 0], label=r"angle $\theta$ [rad]")
    ax_time.scatter(t[~record.feasible], np.zeros(n_missed), marker="x", color="tab:red",
                    s=12, label=f"no new plan ({n_missed} steps)")
    ax_time.set_xlabel("step")
    ax_time.set_ylabel(r"u [N m], $\theta$ [rad]")
    ax_time.set_title("Input and angle over the steps", fontsize=10)
    for ax, headroom in ((ax_phase, 0.3), (ax_time, 0.15)):   # legends above every curve
        add_headroom(ax, fraction=headroom)
        ax.legend(loc="upper center", ncol=3, fontsize=8)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def main(argv: Sequence[str] | None = None) -> int:
    """Command-line entry point of ``python -m safempc``."""
    parser = argparse.ArgumentParser(prog="python -m safempc", description=__doc__.split(
        "\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--horizon", type=int, default=3, help="safety horizon T")
    parser.add_argument("--steps", type=int, default=100, help="closed-loop steps")
    parser.add_argument("--seed", type=int, default=0, help="of the plant's noise and the data")
    parser.add_argument("--plot", default="safempc_demo.png", help="output PNG path")
    parser.add_argument("--solver", choices=BACKENDS, default="ipopt",
                        help="NLP backend: interior point, SQP on OSQP, or its real-time "
                             "iteration")
    args = parser.parse_args(argv)
    result = run_demo(horizon=args.horizon, n_steps=args.steps, seed=args.seed,
                      solver=args.solver)
    print(summary(result))
    print(f"  plot                   {plot(result, args.plot)}")
    return 0
