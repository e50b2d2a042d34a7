"""Where MSR's extra time goes in a SAC training step: a `jax.profiler` trace of the jitted
chunk with MSR off and at N = 16, every kernel's time put to a kind and to MSR or the rest.

    python benchmarks/msr_profile.py [--n 16] [--steps 200] [--chunks 5]

The step is msr_overhead.py's (the paper's networks, batch 256, one env step and one
gradient step on `point`). Each kernel of the trace is matched to its instruction in the
optimised HLO and put to a kind by what that instruction computes: matmul (a dot, or a
cuBLAS / Triton GEMM), rng (threefry), reduction, data movement (copies, broadcasts,
concatenation, slices, gathers) or elementwise; and to MSR where its ops come from
`jax.named_scope("msr")` (the MSR gradient in `agents.common.add_msr_grad`). Writes
benchmarks/results/msr_profile-<device>.json and .md.
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import os
import re
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import jax

import envs
from msr_jax.msr import MSRConfig
from msr_jax.runner.devices import device_tag, machine_info

RESULTS = Path(__file__).resolve().parent / "results"
KINDS = ("matmul", "rng", "reduction", "data movement", "elementwise", "unmatched")
MOVES = {"concatenate", "broadcast", "copy", "slice", "dynamic-slice", "dynamic-update-slice", "transpose",
         "reshape", "bitcast", "pad", "gather", "scatter", "parameter", "constant", "tuple", "get-tuple-element",
         "iota", "copy-start", "copy-done", "bitcast-convert", "convert", "select"}
_INSTR = re.compile(r"^\s*(?:ROOT\s+)?%?([\w.\-]+)\s*=\s*\S.*?\s([a-z][\w\-]*)\(")
_COMP = re.compile(r"^\s*(?:ENTRY\s+)?%?([\w.\-]+)\s.*\{\s*$")


def hlo_index(text: str) -> tuple[dict, dict]:
    """(instruction name -> (opcode, called computations, op_names, custom-call target),
    computation name -> its instruction names) of an optimised HLO module's text."""
    instrs, comps, current = {}, collections.defaultdict(list), None
    for line in text.splitlines():
        m = _INSTR.match(line)
        if m and current is not None:
            name, opcode = m.groups()
            calls = re.findall(r"(?:calls|to_apply|body|condition|branch_computations)=\{?%?([\w.\-, %]+)\}?", line)
            called = [c.strip().lstrip("%") for group in calls for c in group.split(",") if c.strip()]
            target = re.search(r'custom_call_target="([^"]+)"', line)
            op_name = re.search(r'op_name="([^"]*)"', line)
            instrs[name] = (opcode, called, [op_name.group(1)] if op_name else [], target.group(1) if target else "")
            comps[current].append(name)
            continue
        c = _COMP.match(line)
        if c and "=" not in line.split("{")[0]:
            current = c.group(1)
    return instrs, comps


def describe(name: str, instrs: dict, comps: dict) -> tuple[str, bool]:
    """(kind, from MSR's scope) of the top-level instruction `name`: by every op it fuses."""
    ops, names, targets, todo, seen = set(), [], [], [name], set()
    while todo:
        n = todo.pop()
        if n in seen or n not in instrs:
            continue
        seen.add(n)
        opcode, called, op_names, target = instrs[n]
        ops.add(opcode)
        names += op_names
        targets.append(target)
        for c in called:
            todo += comps.get(c, [])
    t = " ".join(targets).lower()
    joined = " ".join(names)
    msr = bool(re.search(r"(^|/)msr(/|$)", joined))
    if {"dot", "convolution"} & ops or any(k in t for k in ("gemm", "matmul", "cublas", "triton")):
        return "matmul", msr
    if "threefry" in joined or "random_bits" in joined or "rng-bit-generator" in ops:
        return "rng", msr
    if {"reduce", "reduce-window"} & ops:
        return "reduction", msr
    if ops <= MOVES | {"fusion"}:
        return "data movement", msr
    return "elementwise", msr


def _device_events(trace_dir: str) -> tuple[list[tuple[str, str, float]], bool]:
    """((HLO op or event name, event name, µs) of the device's events in the trace, whether a
    GPU's): the GPU's streams, or on a CPU the XLA runtime's threads."""
    path = (glob.glob(f"{trace_dir}/**/perfetto_trace.json.gz", recursive=True)
            or glob.glob(f"{trace_dir}/**/*.trace.json.gz", recursive=True))
    data = json.load(gzip.open(path[0]))
    events = data["traceEvents"] if isinstance(data, dict) else data
    procs = {e["pid"]: e["args"].get("name", "") for e in events
             if e.get("ph") == "M" and e.get("name") == "process_name"}
    threads = {(e["pid"], e.get("tid")): e["args"].get("name", "") for e in events
               if e.get("ph") == "M" and e.get("name") == "thread_name"}
    gpu = {p for p, n in procs.items() if "GPU" in n or "/device:" in n}
    out = []
    for e in events:
        if e.get("ph") != "X" or "dur" not in e:
            continue
        on_device = e["pid"] in gpu if gpu else "XLA" in threads.get((e["pid"], e.get("tid")), "")
        if on_device:
            args = e.get("args") or {}
            out.append((args.get("hlo_op") or e["name"], e["name"], float(e["dur"])))
    return out, bool(gpu)


def profile(n: int | None, steps: int, chunks: int, repeats: int) -> dict:
    """One variant (MSR off for n=None): its time per step outside the profiler and its kernels."""
    import msr_overhead

    msr = MSRConfig(enabled=False) if n is None else MSRConfig(enabled=True, num_perturbations=n)
    b = msr_overhead.build("sac", msr, steps, count_flops=False)
    chunk, state = b["chunk"], b["state"]
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        state, m = chunk(state)
        jax.block_until_ready(m)
        times.append((time.perf_counter() - t0) / b["steps"])
    instrs, comps = hlo_index(chunk.lower(state).compile().as_text())
    with tempfile.TemporaryDirectory() as tmp:
        with jax.profiler.trace(tmp, create_perfetto_trace=True):
            for _ in range(chunks):
                state, m = chunk(state)
                jax.block_until_ready(m)
        events, on_gpu = _device_events(tmp)
    kinds = collections.defaultdict(float)
    scope = collections.defaultdict(float)
    kernels = collections.defaultdict(float)
    norm = {k.replace(".", "_").replace("-", "_"): k for k in instrs}
    for name, kernel, us in events:
        hlo = name if name in instrs else norm.get(name.replace(".", "_").replace("-", "_"))
        if hlo is None and not on_gpu:
            continue  # the CPU runtime's own spans (thunk executor, thread pool), around the ops
        kind, in_msr = describe(hlo, instrs, comps) if hlo else ("unmatched", False)
        per_step = us / (chunks * b["steps"])
        kinds[kind] += per_step
        scope["msr" if in_msr else "rest"] += per_step
        kernels[(name, kernel, kind, in_msr)] += per_step
    top = sorted(kernels.items(), key=lambda kv: -kv[1])[:20]
    return {"s_per_step": statistics.median(times), "device_us_per_step": sum(kinds.values()),
            "kernels_per_step": len(events) / (chunks * b["steps"]),
            "us_per_step_by_kind": {k: kinds.get(k, 0.0) for k in KINDS},
            "us_per_step_by_scope": dict(scope),
            "top_kernels": [{"hlo_op": k[0], "kernel": k[1], "kind": k[2], "msr": k[3], "us_per_step": v}
                            for k, v in top]}


def markdown(result: dict, n: int) -> str:
    off, on = result["off"], result[f"N={n}"]
    lines = [f"# MSR profile, {result['device']}", "",
             f"SAC training step (msr_overhead.py's: [256, 256], batch 256, one env + one gradient step on "
             f"`point`), MSR off and at N = {n}; `python {' '.join(result['command'])}` on {result['time']}.", "",
             f"Wall time per step: {off['s_per_step'] * 1e6:.1f} µs off, {on['s_per_step'] * 1e6:.1f} µs at N = {n} "
             f"(**{on['s_per_step'] / off['s_per_step']:.2f}×**). Kernel time per step: "
             f"{off['device_us_per_step']:.1f} µs off, {on['device_us_per_step']:.1f} µs on; kernels per step "
             f"{off['kernels_per_step']:.0f} → {on['kernels_per_step']:.0f}.", "",
             "| kind | off (µs/step) | MSR on (µs/step) | extra |", "|---|---|---|---|"]
    for k in KINDS:
        a, b = off["us_per_step_by_kind"][k], on["us_per_step_by_kind"][k]
        lines.append(f"| {k} | {a:.1f} | {b:.1f} | {b - a:+.1f} |")
    lines += ["", f"In MSR's scope at N = {n}: {on['us_per_step_by_scope'].get('msr', 0.0):.1f} µs/step of kernels; "
              f"the rest {on['us_per_step_by_scope'].get('rest', 0.0):.1f} (off: "
              f"{off['us_per_step_by_scope'].get('rest', 0.0):.1f}).", "",
              f"Top kernels at N = {n}:", "", "| HLO op | kernel | kind | MSR | µs/step |", "|---|---|---|---|---|"]
    for t in on["top_kernels"]:
        kernel = "" if t["kernel"] == t["hlo_op"] else f"`{t['kernel'][:60]}`"
        lines.append(f"| `{t['hlo_op'][:40]}` | {kernel} | {t['kind']} | {'yes' if t['msr'] else ''} "
                     f"| {t['us_per_step']:.2f} |")
    return "\n".join(lines) + "\n"


def main(argv=None):
    envs.setup()  # the XLA:CPU flags, before anything starts a JAX backend
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--n", type=int, default=16, help="MSR's perturbations N")
    p.add_argument("--steps", type=int, default=200, help="training steps per chunk")
    p.add_argument("--chunks", type=int, default=5, help="chunks traced per variant")
    p.add_argument("--repeats", type=int, default=5, help="chunks timed per variant, outside the profiler")
    p.add_argument("--tag", default=None)
    p.add_argument("--out", default=str(RESULTS))
    args = p.parse_args(argv)
    if min(args.n, args.steps, args.chunks, args.repeats) < 1:
        p.error("--n, --steps, --chunks and --repeats must be >= 1")
    result = {"benchmark": "msr_profile", "device": args.tag or device_tag(), "machine": machine_info(),
              "time": time.strftime("%Y-%m-%dT%H:%M:%S"), "command": ["benchmarks/msr_profile.py", *sys.argv[1:]],
              "xla_flags": os.environ.get("XLA_FLAGS", ""),
              "off": profile(None, args.steps, args.chunks, args.repeats),
              f"N={args.n}": profile(args.n, args.steps, args.chunks, args.repeats)}
    out = Path(args.out) / f"msr_profile-{result['device']}"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(result, indent=2) + "\n")
    md = markdown(result, args.n)
    out.with_suffix(".md").write_text(md)
    print(md)
    print(f"wrote {out}.json and .md")


if __name__ == "__main__":
    main()
