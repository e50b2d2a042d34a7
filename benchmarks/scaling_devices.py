"""Env steps/s and time to a success rate against the number of devices, the same command each time.

    python benchmarks/scaling_devices.py --devices 1 2 4                       # on a GPU machine
    python benchmarks/scaling_devices.py --devices 1 2 4 --force-cpu-devices   # forced CPU devices

Two layouts (`--modes`): `data`, one seed whose envs are split over the devices (the
global batch fixed, so more devices do the same work: the ideal is a rate N times one
device's); `seeds`, one seed per device (the work grows with N; the ideal keeps each
seed's rate). Each point is one `train.py` process with `--devices N`, stopping at the
first periodic evaluation at >= `--threshold`. With `--force-cpu-devices` the devices
are XLA:CPU devices of this host's cores, so the figures measure the layout's overhead,
not a speed-up. Writes benchmarks/results/scaling_devices-<task>-<device>.json.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))


def point(algo: str, task: str, mode: str, n: int, threshold: float, forced: int | None, extra: list[str],
          run_dir: Path) -> dict:
    env = dict(os.environ)
    if forced:
        env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={forced}").strip()
    seeds = n if mode == "seeds" else 1
    cmd = [sys.executable, str(ROOT / "train.py"), "--algo", algo, "--task", task, "--devices", str(n),
           "--num-seeds", str(seeds), "--eval-every", "1", "--eval-episodes", "100", "--continuity-goals", "0",
           "--target-success", str(threshold), "--no-progress", "--log", "none", "--no-compile-cache",
           "--run-dir", str(run_dir), *extra]
    t0 = time.perf_counter()
    p = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True)
    out = {"mode": mode, "devices": n, "num_seeds": seeds, "process_s": time.perf_counter() - t0,
           "returncode": p.returncode}
    if p.returncode != 0:
        return {**out, "error": p.stderr.strip().splitlines()[-3:]}
    from time_to_success import to_threshold

    s = json.loads((run_dir / "summary.json").read_text())
    return {**out, **to_threshold(run_dir, threshold, s), "steps_per_second_per_seed": s["steps_per_second_per_seed"],
            "layout": "data parallel" if "data parallel" in p.stdout else ("seeds" if seeds > 1 else "one device"),
            "machine_devices": s["machine"]["devices"]}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--algo", default="ppo")
    p.add_argument("--task", default="point")
    p.add_argument("--devices", type=int, nargs="+", default=[1, 2, 4])
    p.add_argument("--modes", nargs="+", default=["data", "seeds"], choices=["data", "seeds"])
    p.add_argument("--threshold", type=float, default=0.9)
    p.add_argument("--force-cpu-devices", action="store_true", help="XLA:CPU devices, max(--devices) of them")
    p.add_argument("--out", default=str(ROOT / "benchmarks" / "results"))
    p.add_argument("--tag", default=None)
    args, extra = p.parse_known_args(argv)  # the rest goes to train.py (e.g. --total-steps)
    if min(args.devices) < 1:
        p.error("--devices: counts must be >= 1")
    forced = max(args.devices) if args.force_cpu_devices else None
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for mode in args.modes:
            for n in args.devices:
                r = point(args.algo, args.task, mode, n, args.threshold, forced, extra, Path(tmp) / f"{mode}{n}")
                rows.append(r)
                print(json.dumps({k: v for k, v in r.items() if k != "machine_devices"}), flush=True)
    for mode in args.modes:  # efficiency against the first count of the mode
        sel = [r for r in rows if r["mode"] == mode and "steps_per_second" in r]
        if sel:
            base = sel[0]
            for r in sel:
                scale = r["devices"] / base["devices"]
                r["efficiency"] = r["steps_per_second"] / (scale * base["steps_per_second"])
    import envs
    from msr_jax.runner.devices import device_tag, machine_info

    envs.setup()  # the XLA:CPU flags, before anything starts a JAX backend
    tag = args.tag or (f"cpu-{os.cpu_count()}core-forced" if forced else device_tag())
    path = Path(args.out) / f"scaling_devices-{args.task}-{tag}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"benchmark": "scaling_devices", "algo": args.algo, "task": args.task,
                                "forced_cpu_devices": forced, "machine": machine_info(),
                                "time": time.strftime("%Y-%m-%dT%H:%M:%S"), "command": " ".join(sys.argv),
                                "extra": extra, "rows": rows}, indent=2) + "\n")
    for r in rows:
        if "efficiency" in r:
            print(f"{r['mode']:>5} {r['devices']} device(s): {r['steps_per_second']:10,.0f} env steps/s  "
                  f"efficiency {r['efficiency']:.2f}  to {args.threshold:.0%}: "
                  f"{r['seconds_to_threshold'] or float('nan'):.1f} s")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
