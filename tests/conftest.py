import envs  # noqa: F401  (sets the XLA:CPU flags before any test starts a jax backend)
