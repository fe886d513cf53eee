"""The safempc experiment runner (not an installed package).

Run from the repository root as ``python -m experiments ...``; ``--help`` lists the
sub-commands: ``static`` and ``dynamic`` exploration of the inverted pendulum, the episodic
``cartpole`` comparison of SafeMPC and cautious MPC, ``sweep`` (a grid on parallel
workers: local processes or a Dask cluster) and ``plot`` (redraw and overlay runs). The
modules:

- :mod:`experiments.registry` -- the experiments by name, and the ``Experiment`` protocol
  every experiment module satisfies (the runner, command line, status, sweep and plots
  read them only through it);
- :mod:`experiments.config` -- frozen configurations, TOML and ``key=value`` overrides;
- :mod:`experiments.results` -- run directories, atomic writes, checkpoints;
- :mod:`experiments.units` -- unit keys, finding units by their fields;
- :mod:`experiments.learning` -- the per-seed GP setup shared by all experiments;
- :mod:`experiments.setup_cache` -- setups shared by the runs of a sweep;
- :mod:`experiments.progress`, :mod:`experiments.runner` -- progress bars, in-process and
  parallel execution (the coordinator, the one writer of a run's files);
- :mod:`experiments.unit_io`, :mod:`experiments.executors` -- a unit as a task that reads
  nothing from disk and returns its results; local process pools and Dask behind one
  executor interface;
- :mod:`experiments.static_exploration`, :mod:`experiments.dynamic_exploration`,
  :mod:`experiments.cartpole_episodes` -- the experiments, with their figures in
  :mod:`experiments.static_plots`, :mod:`experiments.dynamic_plots`,
  :mod:`experiments.cartpole_plots`;
- :mod:`experiments.plots`, :mod:`experiments.sweep`, :mod:`experiments.status`,
  :mod:`experiments.cli`.
"""
