"""Training with Stable-Baselines3 (the ``train`` extra, imported lazily): the shared driver
(:mod:`tunnel_marl.training.driver`) and the recipes ``tunnel-marl train`` runs
(:mod:`tunnel_marl.training.recipes`; ``baselines/*.py`` are CleanRL-style files over them)."""
