"""PPO for the I-PHYRE game: networks, GAE, losses, rollout, update, the jitted training loop,
checkpoints and the host driver (see docs/ppo.md).

XLA:CPU settings (one CPU device per core, no concurrency-optimised scheduler, which deadlocked
vmapped training) are applied by `vsfl.configure_xla()`: the command line calls it; a program
that trains through the library calls it before its first JAX computation.
"""

