"""Experiment scripts, installed as ``tunnel_marl.experiments``.

Each script is single-file (a typed config dataclass, ``main(cfg)``, a ``__main__`` that
parses flags) and runs either as ``python experiments/NAME.py`` from a checkout or as
``python -m tunnel_marl.experiments.NAME``. The scripts sit above the library: they import
it, and of the library only ``tunnel-marl reproduce`` imports them (tests/test_layering.py).
"""
