"""Helpers every layer may use: output directories and atomic writers
(:mod:`tunnel_marl.util.outputs`) and the reader of dataclass field docstrings
(:mod:`tunnel_marl.util.dataclass_docs`). Imports nothing else of the package."""
