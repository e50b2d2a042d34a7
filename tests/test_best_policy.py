"""--final-policy best: each seed's policy of its best periodic evaluation (ties to the later),
kept across a resume, scored by the final evaluation and written as params.msgpack."""

import csv

import jax.numpy as jnp
import numpy as np
import pytest
from flax import serialization

import train
from msr_jax.runner import best
from msr_jax.runner.config import RunConfig


def _params(chunk):  # two seeds; seed s after chunk c holds 10·c + s
    return {"w": jnp.array([[10.0 * chunk], [10.0 * chunk + 1]]), "b": jnp.array([10.0 * chunk, 10.0 * chunk + 1])}


def test_each_seed_keeps_its_best_evaluation_and_a_tie_goes_to_the_later():
    kept = best.empty(2)
    # seed 0 scores 0.1, 0.3, 0.3 (a tie: chunk 3); seed 1 scores 0.5, 0.5, 0.2 (chunk 2)
    for chunk, success in ((1, [0.1, 0.5]), (2, [0.3, 0.5]), (3, [0.3, 0.2])):
        params = _params(chunk)
        kept = best.update(kept, params, success, chunk)
        for leaf in params.values():
            leaf.delete()  # as the next chunk donates the state: what is kept must not be these arrays
    assert kept.chunk.tolist() == [3, 2] and kept.success.tolist() == [0.3, 0.5]
    assert np.asarray(kept.params["w"]).ravel().tolist() == [30.0, 21.0]
    assert np.asarray(kept.params["b"]).tolist() == [30.0, 21.0]


def test_a_seed_without_a_kept_policy_is_scored_on_its_last_and_a_resume_drops_what_it_trains_again():
    kept = best.update(best.empty(2), _params(1), [0.2, 0.0], 1)
    kept = best.update(kept, _params(3), [0.1, 0.4], 3)  # seed 1 improves at chunk 3
    assert kept.chunk.tolist() == [1, 3]
    data = best.to_bytes(kept)
    # Resumed at chunk 2: seed 1's best (chunk 3) lies in what is trained again.
    restored, dropped = best.from_bytes(data, _params(0), start=2)
    assert dropped == [1] and restored.chunk.tolist() == [1, -1] and restored.success[0] == pytest.approx(0.2)
    last = _params(9)
    assert np.asarray(best.chosen(restored, last)["b"]).tolist() == [10.0, 91.0]
    # Its next evaluation, however poor, replaces the dropped one.
    assert best.update(restored, _params(4), [0.0, 0.0], 4).chunk.tolist() == [1, 4]
    assert best.chosen(best.empty(2), last) is last


def test_best_needs_the_periodic_evaluation():
    with pytest.raises(ValueError, match="--final-policy best: needs the periodic evaluation"):
        RunConfig(final_policy="best")


SAC = ["--algo", "sac", "--total-steps", "8000", "--algo.chunk-steps", "2000", "--algo.learning-starts", "500",
       "--no-progress", "--eval-episodes", "50", "--continuity-goals", "0", "--checkpoint-every", "1"]


def test_a_run_scores_its_best_periodic_policy_and_a_resume_keeps_it(tmp_path, capsys):
    run = tmp_path / "run"
    s = train.main([*SAC, "--eval-every", "1", "--final-policy", "best", "--run-dir", str(run)])["summary"]
    curve = [float(r["eval_success_rate"]) for r in csv.DictReader(open(run / "metrics.csv"))]
    assert len(curve) == 4
    top = max(curve)
    chunk = max(i for i, v in enumerate(curve) if v == top) + 1  # the later of equal ones, as chunks done
    assert s["final_policy"] == "best" and s["best_chunk_per_seed"] == [chunk]
    assert s["best_periodic_success_per_seed"] == [pytest.approx(top)]
    assert f"per seed after chunk {chunk}\n" in capsys.readouterr().out
    # params.msgpack is the policy scored, the one kept
    saved = serialization.msgpack_restore((run / best.FILE).read_bytes())
    assert (run / "params.msgpack").read_bytes() == serialization.msgpack_serialize(saved["params"])
    assert saved["chunk"].tolist() == [chunk]
    # A resume of the finished run evaluates the kept policy again, not the last one.
    before = (run / "params.msgpack").read_bytes()
    again = train.main(["--resume", str(run), "--no-progress"])["summary"]
    assert again["best_chunk_per_seed"] == [chunk] and (run / "params.msgpack").read_bytes() == before
    assert again["success_rate"] == s["success_rate"]


@pytest.mark.slow
def test_without_a_usable_best_record_the_run_says_it_scored_the_last_policy(tmp_path, capsys):
    """A finished `last` run resumed with --final-policy best, or one whose record is unreadable:
    the final evaluation scores the last policy, and both lines say so (no evaluation is to come)."""
    run = tmp_path / "run"
    train.main([*SAC, "--eval-every", "1", "--run-dir", str(run)])
    capsys.readouterr()
    s = train.main(["--resume", str(run), "--final-policy", "best", "--no-progress"])["summary"]
    out = capsys.readouterr().out
    assert s["best_chunk_per_seed"] == [None]
    assert "scored the last policy: no best policy is recorded" in out and "after chunk" not in out, out
    (run / best.FILE).write_bytes(b"cut sho")
    train.main(["--resume", str(run), "--final-policy", "best", "--no-progress"])
    out = capsys.readouterr().out
    assert f"{best.FILE} could not be read" in out and "none is recorded, so the final evaluation scores the last " \
        "policy" in out and "evaluations to come" not in out, out
