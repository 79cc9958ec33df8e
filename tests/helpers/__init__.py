"""Shared test helpers: independent references (numpy loops, exact solvers) and scene builders.

Test modules import from here, never from one another.
"""
