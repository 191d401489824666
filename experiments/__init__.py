"""Experiment scripts, installed as ``tunnel_marl.experiments``.

Each script is single-file (a typed config dataclass, ``main(cfg)``, a ``__main__`` that
parses flags) and runs either as ``python experiments/NAME.py`` from a checkout or as
``python -m tunnel_marl.experiments.NAME``.
"""
