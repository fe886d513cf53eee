"""``python -m experiments``: see :mod:`experiments.cli`."""

try:
    from experiments.cli import main
except ModuleNotFoundError as error:
    if error.name != "tqdm":
        raise
    raise SystemExit('python -m experiments needs the "experiments" extra: '
                     'pip install -e ".[experiments]" (from the repository root)') from None

raise SystemExit(main())
