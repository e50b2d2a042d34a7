"""Checkpoint digests: a corrupt or half-written checkpoint is caught, named, set aside (never
deleted), and the newest one that verifies restores exactly; checkpoints from before digests
(tests/data/v1-run) still restore."""

import random
import shutil
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from msr_jax.runner import checkpoint
from msr_jax.runner.checkpoint import Checkpointer, CheckpointError

ROOT = Path(__file__).resolve().parents[1]


@struct.dataclass
class Buffer:
    data: jax.Array
    info: jax.Array | None = None  # an empty field, as replay.Transition has


def _state(seed: int) -> dict:
    """A small train-state-like pytree whose every leaf depends on `seed`."""
    k1, k2 = jax.random.split(jax.random.PRNGKey(seed))
    return {"params": {"w": jax.random.normal(k1, (64, 32)), "b": jnp.full((32,), seed, jnp.float32)},
            "buffer": Buffer(data=jax.random.randint(k2, (256, 4), 0, 1000, jnp.int32)),
            "step": jnp.asarray(seed * 125, jnp.int32), "rng": k2}


def _saved(tmp_path, chunks=(1, 2, 3)):
    ckpt = Checkpointer(tmp_path)
    for c in chunks:
        ckpt.save(c, _state(c))
    ckpt.close()
    return tmp_path / "checkpoints"


def _assert_same(a, b):
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    assert jax.tree.structure(a) == jax.tree.structure(b) and len(la) == len(lb) == 5
    for x, y in zip(la, lb):
        assert np.asarray(x).dtype == np.asarray(y).dtype and np.array_equal(np.asarray(x), np.asarray(y))


def _data_files(step_dir: Path) -> list[Path]:
    """The array data files orbax wrote (ocdbt's `d/` directories), largest first."""
    files = [f for f in step_dir.rglob("*") if f.is_file() and f.parent.name == "d"]
    assert files
    return sorted(files, key=lambda f: -f.stat().st_size)


def _fresh(tmp_path):
    return Checkpointer(tmp_path)  # a new process's view: nothing cached from the save


def test_a_flipped_bit_is_caught_and_the_previous_checkpoint_restores_exactly(tmp_path):
    ckdir = _saved(tmp_path)
    rng = random.Random(0)
    target = _data_files(ckdir / "3")[0]
    data = bytearray(target.read_bytes())
    pos, bit = rng.randrange(len(data)), rng.randrange(8)
    data[pos] ^= 1 << bit
    target.write_bytes(bytes(data))
    rel = target.relative_to(ckdir / "3")

    ckpt = _fresh(tmp_path)
    assert ckpt.verify(3) == f"digest mismatch in {rel}" and ckpt.verify(2) is None
    assert ckpt.latest() == 3 and ckpt.latest_verified() == 2
    state, chunk = ckpt.restore(_state(0))
    assert chunk == 2
    _assert_same(state, _state(2))
    assert ckpt.skipped == [f"checkpoint {ckdir / '3'} skipped: digest mismatch in {rel}; moved to "
                            f"{ckdir / 'set-aside' / '3'}, not deleted"]
    assert (ckdir / "set-aside" / "3" / rel).read_bytes() == bytes(data)  # kept, bit flip and all

    # Training goes on from chunk 2: the next checkpoint 3 is a new one, and it verifies.
    ckpt.save(3, _state(33))
    ckpt.close()
    again = _fresh(tmp_path)
    state, chunk = again.restore(_state(0))
    assert chunk == 3 and again.skipped == []
    _assert_same(state, _state(33))


def test_64_random_bytes_in_the_two_newest_fall_back_to_the_oldest(tmp_path):
    ckdir = _saved(tmp_path)
    rng = random.Random(1)
    for c in (3, 2):
        target = _data_files(ckdir / str(c))[0]
        data = bytearray(target.read_bytes())
        start = rng.randrange(max(1, len(data) - 64))
        data[start:start + 64] = bytes(rng.randrange(256) for _ in range(64))
        target.write_bytes(bytes(data))

    ckpt = _fresh(tmp_path)
    assert ckpt.latest_verified() == 1
    state, chunk = ckpt.restore(_state(0))
    assert chunk == 1
    _assert_same(state, _state(1))
    assert [line.split(" skipped: ")[0] for line in ckpt.skipped] == [f"checkpoint {ckdir / '3'}",
                                                                      f"checkpoint {ckdir / '2'}"]
    assert all("digest mismatch in" in line and "\n" not in line for line in ckpt.skipped)
    assert sorted(p.name for p in (ckdir / "set-aside").iterdir()) == ["2", "3"]


def _killed(*args, **kwargs):  # stands in for checkpoint._file_digests: the process dies after
    raise KeyboardInterrupt  # orbax wrote the data, before the digest


def test_a_checkpoint_cut_before_its_digest_is_skipped(tmp_path, monkeypatch):
    ckpt = Checkpointer(tmp_path)
    ckpt.save(1, _state(1))
    ckpt.save(2, _state(2))
    monkeypatch.setattr(checkpoint, "_file_digests", _killed)
    with pytest.raises(KeyboardInterrupt):
        ckpt.save(3, _state(3))
    monkeypatch.undo()
    ckdir = tmp_path / "checkpoints"
    assert (ckdir / "3" / "default").is_dir() and not (ckdir / "3" / "sha256.json").exists()

    fresh = _fresh(tmp_path)
    assert fresh.verify(3) == "no digest (cut before its digest was written)"
    assert fresh.latest() == 3 and fresh.latest_verified() == 2
    state, chunk = fresh.restore(_state(0))
    assert chunk == 2 and len(fresh.skipped) == 1 and "no digest" in fresh.skipped[0]
    _assert_same(state, _state(2))


def test_a_run_killed_before_its_first_digest_restores_that_checkpoint_with_a_note(tmp_path, monkeypatch):
    ckpt = Checkpointer(tmp_path)
    monkeypatch.setattr(checkpoint, "_file_digests", _killed)
    with pytest.raises(KeyboardInterrupt):
        ckpt.save(1, _state(1))  # the first checkpoint of a run with digests, cut: not "from before digests"
    monkeypatch.undo()
    fresh = _fresh(tmp_path)
    state, chunk = fresh.restore(_state(0))  # orbax finalised it; nothing better exists
    assert chunk == 1 and fresh.skipped == ["chunk 1: restored without a digest (cut before its digest was written)"]
    _assert_same(state, _state(1))
    with pytest.raises(CheckpointError, match=r"checkpoints/1: no digest"):
        _fresh(tmp_path).restore(_state(0), chunk=1)  # asked for by number: verified or refused


def test_nothing_that_verifies_is_one_line_and_deletes_nothing(tmp_path):
    Checkpointer(tmp_path).save(1, _state(1))
    ckdir = tmp_path / "checkpoints"
    data = next(p for p in sorted((ckdir / "1").rglob("*")) if p.is_file() and p.name != "sha256.json"
                and p.stat().st_size > 0)
    raw = bytearray(data.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    data.write_bytes(bytes(raw))
    with pytest.raises(CheckpointError) as err:
        _fresh(tmp_path).restore(_state(0))
    name = data.relative_to(ckdir / "1")
    assert str(err.value) == (f"checkpoints in {ckdir} could not be read: none of 1 verifies and restores "
                              f"(the newest, chunk 1: digest mismatch in {name})")
    assert "\n" not in str(err.value) and (ckdir / "1" / "default").is_dir()


def test_a_checkpoint_from_before_digests_restores_and_stays_accepted(tmp_path):
    # tests/data/v1-run: HER on point (8 envs, 1000 env steps a chunk, learning_starts 200,
    # buffer 512 = 64 rows per env, horizon 50) stopped after chunk 1, with no digest.
    from msr_jax import config_json, experiment
    from msr_jax.runner.config import Sweep

    shutil.copytree(ROOT / "tests" / "data" / "v1-run", tmp_path / "v1")
    exp = config_json.load(tmp_path / "v1")
    agent, env = experiment.build(exp)
    like = jax.eval_shape(jax.vmap(agent.init), Sweep().keys(1)(exp.run.seed))
    ckpt = Checkpointer(tmp_path / "v1")
    assert ckpt.verify(1) is None and ckpt.latest_verified() == 1
    state, chunk = ckpt.restore(like)
    assert chunk == 1 and ckpt.skipped == []
    assert jax.tree.structure(state) == jax.tree.structure(like)
    assert int(state.step[0]) == 125  # 1000 env steps / 8 envs
    assert int(state.updates[0]) == 125 - 200 // 8 + 1  # one update a step from learning_starts on
    assert int(state.buffer.count[0]) == 64 and int(state.buffer.ptr[0]) == 125 % 64
    assert float(state.stats.finished[0]) == 8 * (125 // 50)  # episodes finished over the 8 envs

    ckpt.save(2, state)  # a resumed old run: its new checkpoints carry digests, the old one stays accepted
    ckpt.close()
    again = _fresh(tmp_path / "v1")
    assert again.verify(1) is None and again.verify(2) is None
    assert (tmp_path / "v1" / "checkpoints" / "2" / "sha256.json").exists()
    assert again.restore(like)[1] == 2 and again.restore(like, chunk=1)[1] == 1


def test_a_checkpoint_of_another_shape_is_said_to_misfit_the_config_not_to_be_corrupt(tmp_path, capfd):
    ckdir = _saved(tmp_path, chunks=(1, 2))
    like = _state(0)
    like["params"]["w"] = jnp.zeros((64, 16))  # config.json edited: a narrower layer
    with pytest.raises(CheckpointError) as err:
        Checkpointer(tmp_path).restore(like)
    assert str(err.value) == (f"checkpoint {ckdir / '2'}: does not fit this config: this config's state has an array "
                              "of shape (64, 16) where the checkpoint holds (64, 32) (its digest verifies: config.json "
                              "was changed after the run wrote it)")
    assert sorted(p.name for p in ckdir.iterdir()) == ["1", "2", checkpoint.FORMAT]  # nothing set aside
    assert capfd.readouterr().err == ""  # neither orbax's log nor its coroutines' reports


# A disk that fills inside orbax's write (RLIMIT_FSIZE makes every write past 2 kB fail, as a
# full disk does, in this process alone): one line, and nothing of orbax's log on stderr.
FULL_DISK = """
import resource, signal, sys
import numpy as np
from msr_jax.runner import rundir
from msr_jax.runner.checkpoint import Checkpointer
ckpt = Checkpointer(sys.argv[1])
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
resource.setrlimit(resource.RLIMIT_FSIZE, (2000, resource.RLIM_INFINITY))
try:
    rundir.guarded(ckpt.save, 1, {"a": np.arange(100_000.0)}, what="checkpoint 1")
except rundir.RunIOError as err:
    print(err)
"""


def test_a_disk_that_fills_inside_orbax_is_one_line_and_orbax_says_nothing(tmp_path):
    import subprocess
    import sys

    p = subprocess.run([sys.executable, "-c", FULL_DISK, str(tmp_path)], cwd=ROOT, capture_output=True, text=True,
                       timeout=300)
    assert (p.stdout, p.stderr) == ("checkpoint 1 could not be written: File too large\n", "")


# A state laid out over 4 (forced CPU) devices, seeds on the "seed" axis as the run lays them out.
SAVE_ON_FOUR = """
import sys
import jax, numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from msr_jax.runner.checkpoint import Checkpointer
mesh = Mesh(np.array(jax.devices()[:4]), ("seed",))
seeds = NamedSharding(mesh, PartitionSpec("seed"))
values = {"w": np.random.default_rng(0).standard_normal((4, 64, 32)).astype(np.float32),
          "step": np.arange(4, dtype=np.int32)}
state = {k: jax.device_put(v, seeds) for k, v in values.items()}
assert len(state["w"].sharding.device_set) == 4
ckpt = Checkpointer(sys.argv[1])
ckpt.save(1, state)
ckpt.close()
np.savez(sys.argv[1] + "/values.npz", **values)
"""


def test_a_checkpoint_written_on_four_devices_restores_bit_for_bit_onto_one(tmp_path):
    import os
    import subprocess
    import sys

    env = {**os.environ, "XLA_FLAGS": os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4"}
    p = subprocess.run([sys.executable, "-c", SAVE_ON_FOUR, str(tmp_path)], cwd=ROOT, env=env, capture_output=True,
                       text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    saved = np.load(tmp_path / "values.npz")
    like = {"w": jnp.zeros((4, 64, 32), jnp.float32), "step": jnp.zeros((4,), jnp.int32)}
    state, chunk = Checkpointer(tmp_path).restore(like)
    assert chunk == 1 and len(state["w"].sharding.device_set) == 1
    for k in like:
        assert np.asarray(state[k]).tobytes() == saved[k].tobytes()
