"""The run dir's CSV logs on resume, in-process: what is kept, what is dropped, what is widened."""

import csv

import pytest

from msr_jax.runner.rundir import CsvLog, RunDirError


def _read(path):
    with open(path, newline="") as f:
        return list(csv.reader(f))


def test_a_column_first_given_on_resume_widens_the_header_instead_of_being_dropped(tmp_path):
    path = tmp_path / "metrics.csv"
    path.write_text("chunk,return_mean\n0,-5.0\n1,-4.0\n2,-3.0\n")
    log = CsvLog(path, keep_chunks=2, log=lambda _: None)  # checkpoint at chunk 2: row 2 is trained again
    log.write({"chunk": 2, "return_mean": -2.5, "eval_success_rate": 0.25})
    log.write({"chunk": 3, "return_mean": -2.0, "eval_success_rate": float("nan")})
    log.close()
    assert _read(path) == [["chunk", "return_mean", "eval_success_rate"], ["0", "-5.0", ""], ["1", "-4.0", ""],
                           ["2", "-2.5", "0.25"], ["3", "-2.0", "nan"]]
    # A second resume keeps the widened rows, the empty cells included.
    CsvLog(path, keep_chunks=4, log=lambda _: None).close()
    assert _read(path)[1:3] == [["0", "-5.0", ""], ["1", "-4.0", ""]]


def test_a_row_with_a_valid_chunk_and_garbage_after_it_or_a_repeated_chunk_is_dropped(tmp_path):
    path = tmp_path / "metrics.csv"
    huge = "9" * 200_000  # past csv's field size limit
    path.write_text("chunk,return_mean,success_rate\n0,-5.0,0.1\n1,-4.0,0.2\n1,garbage\n1,-1.0,0.9\n"
                    f"2,x,0.3\n2,-3.0,0.3,7\n{huge},1,1\n2,{huge},0.3\n")
    said = []
    log = CsvLog(path, keep_chunks=3, log=said.append)
    log.close()
    assert _read(path) == [["chunk", "return_mean", "success_rate"], ["0", "-5.0", "0.1"], ["1", "-4.0", "0.2"]]
    assert said == [f"{path}: 6 unreadable row(s) left out"]


def test_a_log_that_is_a_directory_is_one_line(tmp_path):
    (tmp_path / "metrics.csv").mkdir()
    with pytest.raises(RunDirError, match="metrics.csv: not a file; move it away to resume"):
        CsvLog(tmp_path / "metrics.csv", keep_chunks=1)


def test_overwrite_leaves_nothing_of_the_run_before_not_its_plots_nor_its_tensorboard_events(tmp_path):
    from msr_jax.runner.rundir import LOCK, MARK, RunDirLock, prepare_run_dir

    run = prepare_run_dir(tmp_path / "r")
    for name in ("config.json", "summary.json", "heatmap.png", "heatmap_s1_x2.png", "curves.png",
                 "events.out.tfevents.1797517873.vm", "timing.csv.tmp"):
        (run / name).write_text("old")
    (run / "checkpoints" / "4").mkdir(parents=True)
    (run / "wandb" / "run-1").mkdir(parents=True)
    with RunDirLock(run):
        with pytest.raises(RunDirError, match="already holds a run"):
            prepare_run_dir(run)
        prepare_run_dir(run, overwrite=True)
        assert sorted(p.name for p in run.iterdir()) == [LOCK, MARK]


def test_a_full_disk_while_writing_results_names_the_file_and_leaves_it_whole_or_absent(tmp_path, monkeypatch):
    import errno
    import io
    import os

    from msr_jax.runner import rundir

    class FullDisk(io.BytesIO):
        def write(self, data):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    real_open = open
    monkeypatch.setattr(rundir, "open", lambda path, mode="r", *a, **k: FullDisk() if "w" in mode
                        else real_open(path, mode, *a, **k), raising=False)
    (tmp_path / "summary.json").write_text('{"before": 1}')
    for name in ("summary.json", "params.msgpack"):
        with pytest.raises(rundir.RunIOError) as err:
            rundir.write_atomic(tmp_path / name, "{}")
        assert str(err.value) == f"{tmp_path / name} could not be written: No space left on device"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["summary.json"]
    assert (tmp_path / "summary.json").read_text() == '{"before": 1}'
