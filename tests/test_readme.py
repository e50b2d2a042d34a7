"""Every command in the fenced bash blocks of the README and of docs/*.md runs, with a tiny
budget added, so the docs cannot drift from the code. A line that is neither
`python train.py ...`, `python -m msr_jax.reproduce ...` nor the install/test lines fails the
test: a new kind of command needs a runner here. Blocks marked `sh` (several processes,
a cluster launcher) and `python` are read, not run."""

import json
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

import train
from msr_jax import reproduce

ROOT = Path(__file__).resolve().parents[1]
# What each command gets on top of its own flags: enough to run every code path, no more.
# (The adjacent-goal grids are covered by test_evaluator and test_e2e; none here.)
TINY_TRAIN = ["--total-steps", "64", "--num-envs", "4", "--eval-episodes", "4", "--continuity-goals", "0",
              "--no-progress"]
TINY_REPRODUCE = ["--total-steps", "64", "--num-envs", "4", "--eval-episodes", "4", "--continuity-goals", "0",
                  "--seeds", "1", "--no-progress"]
# Dropped from the README's line, given tiny instead.
OVERRIDDEN = {"--total-steps", "--seeds", "--num-seeds", "--num-envs"}
# PyTorch's CPU build for the SB3 tests, then the lint and this very suite: .ci/run
INSTALL_AND_TEST = ("pip install 'torch==2.13.*' --extra-index-url https://download.pytorch.org/whl/cpu"
                    " && pip install -e '.[test]' && ruff check . && pytest")


DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def doc_commands(path: Path) -> list[str]:
    """The command lines of `path`'s ```bash blocks, comments dropped."""
    text = path.read_text()
    lines = []
    for block in re.findall(r"```bash\n(.*?)```", text, flags=re.S):
        for line in block.splitlines():
            line = line.split(" #")[0].strip()
            if line and not line.startswith("#"):
                lines.append(line)
    return lines


def _argv(line: str, prefix: str) -> list[str]:
    args = shlex.split(line[len(prefix):])
    out, skip = [], False
    for a in args:
        if skip:
            skip = False
        elif a in OVERRIDDEN:
            skip = True
        else:
            out.append(a)
    return out


README_COMMANDS = doc_commands(ROOT / "README.md")
# (the page, the line) of every command in the docs: a command moved from the README to docs/ still runs
DOC_COMMANDS = [(p.relative_to(ROOT).as_posix(), c) for p in DOCS for c in doc_commands(p)]
COMMANDS = [c for _, c in DOC_COMMANDS]


def test_the_readme_opens_with_the_two_commands():
    assert README_COMMANDS[:2] == ["pip install -e . && python train.py", INSTALL_AND_TEST]


def test_the_docs_have_the_commands_this_file_runs():
    assert sum(c.startswith("python train.py") for c in COMMANDS) >= 7  # beside the first, install-and-run line
    assert sum(c.startswith("python -m msr_jax.reproduce") for c in COMMANDS) >= 3


def test_commands_are_read_from_every_page_and_only_from_bash_blocks(tmp_path):
    page = tmp_path / "page.md"
    page.write_text("\n".join([
        "```bash", "python train.py --algo sac  # a comment", "# a comment line", "", "python train.py --help",
        "```", "```sh", "JAX_PROCESS_ID=0 python train.py", "```", "```python", "import msr_jax", "```",
    ]))
    assert doc_commands(page) == ["python train.py --algo sac", "python train.py --help"]
    assert {"README.md", "docs/devices.md", "docs/training.md"} <= {p for p, _ in DOC_COMMANDS}


def test_ci_runs_the_readme_test_command():
    assert INSTALL_AND_TEST in (ROOT / ".ci" / "run").read_text().splitlines()


@pytest.mark.slow
@pytest.mark.parametrize("line", [c for c in COMMANDS if c != INSTALL_AND_TEST],
                         ids=[f"{p}: {c}" for p, c in DOC_COMMANDS if c != INSTALL_AND_TEST])
def test_docs_command_runs(line, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    line = line.removeprefix("pip install -e . && ")
    if line.startswith("python train.py"):
        argv = _argv(line, "python train.py")
        if "--help" in argv:
            with pytest.raises(SystemExit) as e:
                train.main(argv)
            assert e.value.code == 0 and "--algo.msr.beta" in capsys.readouterr().out
            return
        if "--devices" in argv:  # N devices: a child process with N host devices forced (this one has 1)
            devices = argv[argv.index("--devices") + 1]
            flags = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count={devices}".strip()
            p = subprocess.run([sys.executable, str(ROOT / "train.py"), *argv, *TINY_TRAIN, "--run-dir", "r"],
                               env={**os.environ, "XLA_FLAGS": flags}, capture_output=True, text=True, timeout=600)
            assert p.returncode == 0, p.stderr[-3000:]
            assert json.loads((tmp_path / "r" / "summary.json").read_text())["steps"] > 0
            return
        if "--resume" in argv:  # the docs' example dir: a run made here first
            train.main(["--run-dir", "made", *TINY_TRAIN])
            argv[argv.index("--resume") + 1] = "made"
            out = train.main([*argv, "--no-progress"])
        else:
            out = train.main([*argv, *TINY_TRAIN, "--run-dir", "r"])
        assert out["summary"]["steps"] > 0 and (tmp_path / ("made" if "--resume" in argv else "r") /
                                                 "summary.json").exists()
    elif line.startswith("python -m msr_jax.reproduce"):
        argv = _argv(line, "python -m msr_jax.reproduce")
        table = reproduce.main([*argv, *TINY_REPRODUCE, "--out", "out"])
        assert table["rows"] and (tmp_path / "out" / "table.md").exists()
    else:
        pytest.fail(f"docs command with no runner in tests/test_readme.py: {line}")
