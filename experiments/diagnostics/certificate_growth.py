"""Figure 4.1 on the pendulum: the certified safe set grows with data.

One growing set of backup transitions (100, dithered, from states in half the region)
comes in; from its first 0, 25 and 100 points the GP (fixed hyperparameters, fitted once
on 80 random transitions) certifies a level set of the backup's LQR cost-to-go with
:func:`safempc.certify_safe_set` (Theorem 4, one-step positive invariance, the closed
loop's Lipschitz constant in the cost-to-go norm stated from the true plant with 5 % to
spare, as in ``tests/safempc/test_certificate.py``). With 0 points the model is the GP
prior: its mean (the fixed target mean) and its prior std. The figure draws the certified
level sets in the (theta, omega) plane with the data, the shipped quadrilateral and the
level set of the same function that the true plant passes (``largest_verified_scale``, a
sampled oracle, not a proof). The pendulum has no state constraints, so the search is
capped at ``--max-level``.

Each data count is also certified with ``beta = 1`` and with the model's guaranteed
constants instead of a stated Lipschitz constant (``certify_recurrent_set``, one step,
whose only premise is the confidence interval); the table printed lists every level.

Run from the repository root::

    python -m experiments.diagnostics.certificate_growth --out DIR [--max-level 40]
"""

from __future__ import annotations

import os

for _name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_name, "1")

import argparse  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

import safempc as sm  # noqa: E402
from safempc.models.kernels import kernel_diagonal  # noqa: E402

REGION = np.array([0.6, 2.5, 1.0])
COUNTS = (0, 25, 100)


class PriorOnly:
    """The GP before any data: its prior mean (the fixed target mean) and prior variance."""

    def __init__(self, hyperparameters: sm.GPHyperparameters, kernel: str = "matern52"
                 ) -> None:
        self.hyp, self.kernel = hyperparameters, kernel

    def predict(self, Z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        Z = np.asarray(Z, dtype=float)
        n_out = len(self.hyp.signal_variance)
        variance = np.column_stack([
            self.hyp.target_scale[j] ** 2
            * kernel_diagonal(self.kernel, Z, *self.hyp.output(j)[1:3])
            for j in range(n_out)])
        return np.tile(self.hyp.target_mean, (len(Z), 1)), variance


def closed_loop_lipschitz(plant: sm.InvertedPendulum, backup: sm.LQRBackup,
                          half_widths: np.ndarray) -> float:
    """The largest P-norm gain of the true closed loop's Jacobian on a 41 x 41 grid of the
    region (saturated or not), with 5 % to spare: the stated premise."""
    root = np.linalg.cholesky(backup.cost_to_go).T
    grid = np.stack(np.meshgrid(*[np.linspace(-w, w, 41) for w in half_widths]), -1)
    worst, eps = 0.0, 1e-6
    for x in grid.reshape(-1, plant.n_x):
        J = np.column_stack([(plant.step(x + eps * e, backup(x + eps * e))
                              - plant.step(x - eps * e, backup(x - eps * e))) / (2 * eps)
                             for e in np.eye(plant.n_x)])
        worst = max(worst, np.linalg.norm(root @ J @ np.linalg.inv(root), 2))
    return 1.05 * worst


def certify_all(max_level: float, seed: int = 0) -> dict:
    """Every certificate of the figure and the table, with the data and the oracle."""
    rng = np.random.default_rng(seed)
    plant = sm.InvertedPendulum()
    prior, backup = plant.prior(), sm.LQRBackup.for_plant(plant)
    hyper = sm.GPResidualModel(n_iterations=30).fit(
        *sm.random_transitions(plant, REGION, 80, rng)).hyperparameters_
    lipschitz = closed_loop_lipschitz(plant, backup, REGION[:2])
    states = rng.uniform(-1.0, 1.0, size=(100, 2)) * REGION[:2] * 0.5
    Z, Y = sm.policy_transitions(plant, backup, states, rng, excitation=0.3)
    rows = []
    for n in COUNTS:
        model = PriorOnly(hyper) if n == 0 else \
            sm.GPResidualModel(hyperparameters=hyper).fit(Z[:n], Y[:n])
        for beta in (2.0, 1.0):
            cert = sm.certify_safe_set(prior, model, backup, beta, lipschitz,
                                       lipschitz_metric="lyapunov", max_level=max_level,
                                       max_cells=100_000)
            rows.append({"n": n, "beta": beta, "premise": "stated L", "cert": cert})
        if n > 0:
            guaranteed = sm.GuaranteedResidual(model)
            for beta in (2.0, 1.0):
                cert = sm.certify_recurrent_set(prior, guaranteed, backup, beta,
                                                guaranteed.terms(), steps=1,
                                                max_level=max_level, max_cells=100_000)
                rows.append({"n": n, "beta": beta, "premise": "guaranteed", "cert": cert})
    # The oracle: the largest scale of V(max_level)'s inner polytope the true plant passes.
    top = sm.SafeSetCertificate(level=max_level, c_max=np.inf, search_level=max_level,
                                lyapunov=backup.cost_to_go, decrease_level=0.0, n_cells=0,
                                smallest_radius=0.0, blocking_point=None, seconds=0.0)
    scale = sm.largest_verified_scale(plant, backup, top.polytope(64), n_samples=300,
                                      rng=np.random.default_rng(1), iterations=8)
    return {"plant": plant, "backup": backup, "Z": Z, "rows": rows, "lipschitz": lipschitz,
            "verified_level": max_level * scale ** 2, "max_level": max_level}


def ellipse(P: np.ndarray, level: float, n: int = 200) -> np.ndarray:
    """Boundary points of ``x^T P x = level``, shape (n, 2)."""
    angles = np.linspace(0, 2 * np.pi, n)
    circle = np.column_stack([np.cos(angles), np.sin(angles)])
    return np.sqrt(level) * circle @ np.linalg.inv(np.linalg.cholesky(P))


def plot(result: dict, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    P = result["backup"].cost_to_go
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.6), sharex=True, sharey=True)
    colours = {0: "tab:red", 25: "tab:orange", 100: "tab:blue"}
    for ax, premise, title in zip(axes, ("stated L", "guaranteed"),
                                  ("stated closed-loop Lipschitz constant",
                                   "GP's guaranteed constants (only premise: the CI)")):
        verified = ellipse(P, result["verified_level"])
        ax.fill(*verified.T, color="0.9", label=f"true plant passes (sampled), "
                f"v <= {result['verified_level']:.3g}")
        quad = sm.Polytope(*result["plant"].safe_set).vertices()
        order = np.argsort(np.arctan2(quad[:, 1], quad[:, 0]))
        ax.fill(*quad[order].T, fill=False, ls=":", color="k", label="shipped safe set")
        for n in COUNTS:
            for beta, style in ((2.0, "-"), (1.0, "--")):
                row = next((r for r in result["rows"] if r["n"] == n and r["beta"] == beta
                            and r["premise"] == premise), None)
                if row is None:
                    continue
                level = row["cert"].level
                label = f"{n} points, beta={beta:g}: c = {level:.3g}"
                if level > 0:
                    ax.plot(*ellipse(P, level).T, style, color=colours[n], label=label)
                else:
                    ax.plot([], [], style, color=colours[n], label=label + " (nothing)")
        Z = result["Z"]
        ax.plot(Z[:25, 0], Z[:25, 1], "x", color="tab:orange", ms=4)
        ax.plot(Z[25:, 0], Z[25:, 1], "+", color="tab:blue", ms=4, alpha=0.6)
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("theta [rad]")
        ax.legend(fontsize=7, loc="upper right")
    axes[0].set_ylabel("omega [rad/s]")
    fig.suptitle("Pendulum: certified level sets of x^T P x (Theorem 4) from 0, 25 and "
                 "100 backup transitions (x, +)", fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, required=True, help="directory of the figure")
    parser.add_argument("--max-level", type=float, default=40.0)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    start = time.perf_counter()
    result = certify_all(args.max_level, args.seed)
    print(f"stated Lipschitz constant (P-norm, closed loop): {result['lipschitz']:.4f}; "
          f"the true plant passes v <= {result['verified_level']:.4g} "
          f"(searched up to {args.max_level:g})")
    print(f"{'points':>6} {'beta':>5} {'premise':>11} {'level':>9} {'cells':>7} "
          f"{'seconds':>8}  blocking point")
    for row in result["rows"]:
        cert = row["cert"]
        blocker = "-" if cert.blocking_point is None else np.round(cert.blocking_point, 3)
        print(f"{row['n']:>6} {row['beta']:>5g} {row['premise']:>11} {cert.level:>9.4g} "
              f"{cert.n_cells:>7} {cert.seconds:>8.2f}  {blocker}")
    path = args.out / "certificate_growth.png"
    plot(result, path)
    print(f"wrote {path} in {time.perf_counter() - start:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
