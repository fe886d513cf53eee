"""Solvers that turn a CasADi NLP into a solution.

A leaf package: it never imports ``safempc`` or ``models``.
"""
