"""PPO for the I-PHYRE game: networks, GAE, losses, rollout, update, the jitted training loop,
checkpoints and the host driver (see docs/ppo.md).

XLA:CPU settings (one CPU device per core, no concurrency-optimised scheduler, which deadlocked
vmapped training) are applied by `vsfl._jax_setup` when `vsfl` is imported.
"""

