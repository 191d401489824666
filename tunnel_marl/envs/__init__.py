"""Adapters over the model: the PettingZoo ``ParallelEnv``/AEC env, the Stable-Baselines3
``VecEnv`` (needs the ``train`` extra) and its feature extractor, the text and image renderers,
and what the adapters share (:mod:`tunnel_marl.envs.shared`)."""
