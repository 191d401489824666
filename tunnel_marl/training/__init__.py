"""Training (imported lazily: the ``train`` extra for Stable-Baselines3, the ``ray`` extra for RLlib):
the recipes ``tunnel-marl train --recipe NAME`` runs (:mod:`tunnel_marl.training.recipes`), the settings
they all share (:mod:`tunnel_marl.training.config`), the SB3
driver (:mod:`tunnel_marl.training.driver`), the RLlib trainer (:mod:`tunnel_marl.training.rllib_ppo`)
and the run journal that makes resumes safe (:mod:`tunnel_marl.training.journal`)."""
