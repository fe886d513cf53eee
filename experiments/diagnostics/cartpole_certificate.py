"""The cart-pole's k-step certificate from its seed's first-episode GP, and why it fails.

For one seed of the episodic cart-pole experiment (its configuration's defaults: the fixed
hyperparameters, the 25 initial backup transitions, the sampled Lipschitz constants), it
certifies a k-step recurrent level set of the backup's LQR cost-to-go with
:func:`safempc.certify_recurrent_set` for each ``k`` of ``--steps``, with the GP's
guaranteed constants (only premise: the confidence interval) and with the sampled
constants, and prints the level, ``c_max``, the cells, the time and whether the shipped
safe set lies in the certified set. It then prints, per step, the zonotope tube of the
backup from the origin (a point): its P-norm spread and whether an input straddles a
saturation bound, which is what a cell's tube must beat.

Run from the repository root::

    python -m experiments.diagnostics.cartpole_certificate [--seed 0] [--steps 1,2,5,10] [--setup FILE.npz]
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
from experiments import cartpole_episodes  # noqa: E402
from experiments.learning import initial_gp, lipschitz_from  # noqa: E402
from safempc.certificate_kstep import tube_from_point  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--steps", default="1,2,5,10", help="the k to certify")
    parser.add_argument("--beta", type=float, default=None, help="default: the config's")
    parser.add_argument("--tube-steps", type=int, default=8)
    parser.add_argument("--max-cells", type=int, default=20_000)
    parser.add_argument("--setup", type=Path, default=None,
                        help="an .npz of prepare_seed's output to reuse (else prepared)")
    args = parser.parse_args(argv)
    config = cartpole_episodes.Config()
    beta = config.beta if args.beta is None else args.beta
    start = time.perf_counter()
    if args.setup is not None and args.setup.exists():
        setup = dict(np.load(args.setup))
    else:
        setup = cartpole_episodes.prepare_seed(config, args.seed)
        if args.setup is not None:
            np.savez(args.setup, **setup)
    print(f"seed {args.seed} setup in {time.perf_counter() - start:.0f} s")
    plant = sm.CartPole()
    prior, backup = plant.prior(), sm.LQRBackup.for_plant(plant)
    gp = initial_gp(setup, config, input_map=cartpole_episodes.INPUT_MAP)
    guaranteed = sm.GuaranteedResidual(gp)
    X = sm.Polytope(*plant.state_constraints, bounded=False)
    P = backup.cost_to_go

    def level_of(polytope: sm.Polytope) -> float:
        """The level of V whose set contains the polytope (its largest vertex value)."""
        corners = polytope.vertices()
        return float(np.max(np.einsum("ij,jk,ik->i", corners, P, corners)))

    shipped = level_of(sm.Polytope(*plant.safe_set))
    terminal = level_of(cartpole_episodes.safe_set(config))
    print(f"c_max = {sm.largest_level_inside(P, X):.4g}; the shipped safe set needs "
          f"level {shipped:.4g}, the experiment's terminal set (scaled by "
          f"{config.safe_set_scale:g}) {terminal:.4g}; beta = {beta:g}")
    variants = (("guaranteed", guaranteed, guaranteed.terms()),
                ("sampled", gp, lipschitz_from(setup)))
    for k in (int(v) for v in args.steps.split(",")):
        for name, model, constants in variants:
            cert = sm.certify_recurrent_set(prior, model, backup, beta, constants, k,
                                            state_constraints=X, max_cells=args.max_cells)
            print(f"k = {k:>3} {name:>10}: level {cert.level:.4g} (c_max {cert.c_max:.4g}), "
                  f"{cert.n_cells} cells, {cert.seconds:.1f} s, shipped set inside: "
                  f"{cert.level > 0 and shipped <= cert.level}", flush=True)
    for name, model, constants in variants:
        spreads, straddles = tube_from_point(prior, model, backup, beta, constants,
                                             np.zeros(4), args.tube_steps, P)
        print(f"{name}: the tube from the origin, P-norm spread per step "
              f"{np.round(spreads, 3).tolist()}; an input straddles a bound from step "
              f"{int(np.argmax(straddles)) + 1 if straddles.any() else None}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
