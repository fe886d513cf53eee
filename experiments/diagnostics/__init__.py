"""Diagnostic scripts: they print figures that explain a run (not timing, not tests).

``python -m experiments.diagnostics.cartpole_tube_growth RUN_DIR``: how the cart-pole's
tube grows, step by step and by remainder term.
"""
