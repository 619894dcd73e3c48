"""Thin Hydra entry points: ``cimorl-train``, ``cimorl-eval``, ``cimorl-env-demo``.

The only modules of cimorl that import Hydra; each composes a config and calls the library.
"""
