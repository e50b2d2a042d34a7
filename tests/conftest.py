import os
import tempfile

# Many tests compile the same programs (a run, its killed twin and the resume):
# a session-wide persistent compilation cache lets the repeats load instead of
# recompiling. Set before jax starts; child `train.py` processes inherit it.
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", tempfile.mkdtemp(prefix="msr-jax-test-xla-"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1")

import envs  # noqa: E402,F401  (sets the XLA:CPU flags before any test starts a jax backend)
