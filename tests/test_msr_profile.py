"""benchmarks/msr_profile.py on this CPU: every kernel of the trace is matched to its HLO
instruction, and MSR's kernels (its `jax.named_scope`) appear only where MSR is on. (On a GPU
the same mapping needs XLA's command buffers off, which `gpu.sh msr-profile` does.)"""

import json
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_each_kernel_maps_to_its_op_and_msr_kernels_to_msr(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(ROOT / "benchmarks"))
    monkeypatch.setattr(sys, "argv", ["msr_profile.py"])
    import msr_profile

    msr_profile.main(["--n", "2", "--steps", "2", "--chunks", "1", "--repeats", "1", "--out", str(tmp_path)])
    (path,) = tmp_path.glob("msr_profile-*.json")
    result = json.loads(path.read_text())
    off, on = result["off"], result["N=2"]
    for run in (off, on):
        kinds = run["us_per_step_by_kind"]
        assert kinds["unmatched"] == 0.0 and sum(kinds.values()) > 0
    assert off["us_per_step_by_scope"].get("msr", 0.0) == 0.0
    assert on["us_per_step_by_scope"]["msr"] > 0.0
    assert on["kernels_per_step"] > off["kernels_per_step"]
