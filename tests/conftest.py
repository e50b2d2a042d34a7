import os
import tempfile

# Many tests compile the same programs (a run, its killed twin and the resume):
# a session-wide persistent compilation cache lets the repeats load instead of
# recompiling. Set before jax starts; child `train.py` processes inherit it.
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", tempfile.mkdtemp(prefix="msr-jax-test-xla-"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")  # the small programs too
# The suite is compile-bound on CPU: with LLVM at -O1 a SAC `point` process (its chunk and
# evaluation compiled, two chunks run) takes 19 s instead of 32 s at XLA's default, and the
# chunks run about as fast (benchmarks/results/compile_time-*-optlevel*.json). Children inherit it.
if "--xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=1").strip()

import envs

envs.setup()  # the XLA:CPU flags, before any test starts a jax backend
