"""Dynamics: plants, prior models and the Gaussian-process residual model.

A leaf package: it never imports ``safempc`` or ``solvers``.
"""
