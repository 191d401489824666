"""The model: parameters and their limits, observation and action spaces, per-trial random
streams, the compiled core (numba kernel and its batched wrapper) and the slow reference it
matches bit for bit. Imports nothing else of the package but :mod:`tunnel_marl.util`."""
