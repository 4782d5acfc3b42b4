"""PPO for the I-PHYRE game: networks, GAE, losses, rollout, update, the one training path
(`train.make_train`: init and a jittable per-iteration step, PureJaxRL style) and checkpoints
(see docs/ppo.md). The host loop that runs it with logs and resume is
`vsfl.experiments.loop.run_loop`.

XLA:CPU settings (one CPU device per core, no concurrency-optimised scheduler, which deadlocked
vmapped training) are applied by `vsfl.configure_xla()`: the command line calls it; a program
that trains through the library calls it before its first JAX computation.
"""

