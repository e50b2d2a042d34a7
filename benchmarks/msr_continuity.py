"""Does MSR keep its continuity effect in the fast preset's CPU shape? HER against MSR-HER.

Each run is `python train.py --algo her --task reach [--msr ...] --shape cpu` as typed (this
machine's backend), for `--total-steps` env steps and seed s; runs go HER s0, MSR s0, HER s1, ...
so a cut benchmark still pairs its seeds (`--jobs`: that many at once; `--merge`: runs of earlier
JSONs kept, not rerun). From each run's summary.json it keeps the grid
D_KL (`kl_adjacent`: the KL between the policy at an achievable goal and at its adjacent grid
goals, the paper's continuity measure), success rate, J and the wall time; per variant the mean
and std over seeds, and each MSR variant's D_KL over HER's. The JSON is rewritten after every
run.

    python benchmarks/msr_continuity.py --seeds 3 --variants off preset --total-steps 128000

A variant is `off`, `preset` (the CPU shape's own MSR) or `N=<n>[,f=<batch fraction>]` (f = 1,
the whole batch, unless given).
Writes benchmarks/results/msr_continuity-<task>-<device>.json.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from itertools import chain
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from msr_cpu import parse_variant, versions  # noqa: E402

KEYS = ("kl_adjacent", "success_rate", "return_mean", "num_achievable", "adjacent_success_rate", "return_gap",
        "steps", "train_time_s", "compile_time_s", "eval_time_s", "wall_time_s", "steps_per_second")


def msr_flags(changes: dict | None) -> list[str]:
    if changes is None:
        return []
    names = {"num_perturbations": "--algo.msr.num-perturbations", "batch_fraction": "--algo.msr.batch-fraction"}
    return ["--msr"] + [x for k, v in changes.items() for x in (names[k], str(v))]


def one(args, variant: str, seed: int, run_dir: Path) -> dict:
    cmd = [sys.executable, str(ROOT / "train.py"), "--algo", "her", "--task", args.task, "--shape", "cpu",
           *msr_flags(parse_variant(variant)), "--seed", str(seed), "--total-steps", str(args.total_steps),
           "--eval-episodes", str(args.eval_episodes), "--continuity-goals", str(args.continuity_goals),
           "--no-progress", "--run-dir", str(run_dir)]
    print("$", " ".join(cmd[1:]), flush=True)
    t0 = time.perf_counter()
    p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    out = {"variant": variant, "seed": seed, "command": " ".join(["python", *cmd[1:]]), "returncode": p.returncode,
           "process_wall_s": time.perf_counter() - t0}
    print(f"[{variant}, seed {seed}]", p.stdout[-1500:], p.stderr[-1500:], sep="\n", flush=True)
    if p.returncode != 0 or not (run_dir / "summary.json").exists():
        return {**out, "error": (p.stderr.strip().splitlines() or ["no summary.json"])[-1]}
    s = json.loads((run_dir / "summary.json").read_text())
    msr = json.loads((run_dir / "config.json").read_text())["experiment"]["algo"]["msr"]
    return {**out, "msr": msr if msr["enabled"] else None, **{k: s.get(k) for k in KEYS}}


def aggregate(runs: list[dict], variants: list[str]) -> dict:
    out = {}
    for v in variants:
        done = [r for r in runs if r["variant"] == v and "error" not in r]
        if not done:
            continue
        out[v] = {"seeds": [r["seed"] for r in done]}
        for k in ("kl_adjacent", "success_rate", "return_mean", "num_achievable", "train_time_s"):
            vals = [r[k] for r in done]
            known = [x for x in vals if x is not None]  # no D_KL where no goal was achievable
            out[v][k] = {"mean": statistics.fmean(known) if known else None,
                         "std": statistics.pstdev(known) if known else None, "per_seed": vals}
    if out.get("off", {}).get("kl_adjacent", {}).get("mean"):
        base = out["off"]["kl_adjacent"]["mean"]
        off = dict(zip(out["off"]["seeds"], out["off"]["kl_adjacent"]["per_seed"]))
        for row in out.values():
            row["kl_adjacent_over_off"] = (row["kl_adjacent"]["mean"] or float("nan")) / base
            row["kl_adjacent_over_off_per_seed"] = [  # paired: the same seed's HER
                kl / off[s] if kl is not None and off.get(s) else None
                for s, kl in zip(row["seeds"], row["kl_adjacent"]["per_seed"])]
            row["train_time_over_off"] = row["train_time_s"]["mean"] / out["off"]["train_time_s"]["mean"]
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="reach", choices=["reach", "push"])
    p.add_argument("--variants", nargs="+", default=["off", "preset"])
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--total-steps", type=int, default=128_000)
    p.add_argument("--eval-episodes", type=int, default=200)
    p.add_argument("--continuity-goals", type=int, default=30)
    p.add_argument("--jobs", type=int, default=1, help="train.py processes at once")
    p.add_argument("--merge", nargs="*", default=[], help="earlier JSONs of this benchmark whose runs are kept")
    p.add_argument("--tag", default=None, help="name in the output file (default: the device)")
    p.add_argument("--out", default=str(ROOT / "benchmarks" / "results"))
    args = p.parse_args(argv)
    for v in args.variants:
        try:
            parse_variant(v)
        except ValueError as err:
            p.error(str(err))
    import envs

    envs.setup()
    from msr_jax.runner.devices import device_tag, machine_info

    out = Path(args.out) / f"msr_continuity-{args.task}-{args.tag or device_tag()}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    result = {"benchmark": "msr_continuity", "machine": machine_info(), "versions": versions(),
              "started": time.strftime("%Y-%m-%dT%H:%M:%S"), "task": args.task, "shape": "cpu",
              "command": "python benchmarks/msr_continuity.py " + " ".join(argv if argv is not None else sys.argv[1:]),
              "settings": {k: getattr(args, k) for k in ("seeds", "total_steps", "eval_episodes", "continuity_goals",
                                                         "jobs")},
              "runs": []}
    for old in args.merge:  # earlier runs are kept, not rerun
        result["runs"].extend(r for r in json.loads(Path(old).read_text())["runs"] if "error" not in r)
    done = {(r["variant"], r["seed"]) for r in result["runs"]}
    # HER s0, MSR s0, HER s1, ...: a cut benchmark still pairs its seeds.
    jobs = [(v, seed) for seed in range(args.seeds) for v in args.variants if (v, seed) not in done]
    with tempfile.TemporaryDirectory(prefix="msr_continuity-") as tmp, ThreadPoolExecutor(args.jobs) as pool:
        runs = [pool.submit(one, args, v, seed, Path(tmp) / f"{v.replace(',', '_')}-s{seed}") for v, seed in jobs]
        for future in chain([None], as_completed(runs)):  # the merged runs are written at once
            result["runs"].extend([future.result()] if future else [])
            names = list(dict.fromkeys(["off", *args.variants, *(r["variant"] for r in result["runs"])]))
            result["variants"] = aggregate(sorted(result["runs"], key=lambda r: r["seed"]), names)
            result["finished"] = time.strftime("%Y-%m-%dT%H:%M:%S")
            out.write_text(json.dumps(result, indent=2))
    for v, row in result["variants"].items():
        kl = row["kl_adjacent"]
        print(f"{v:>14}: D_KL {kl['mean']} ± {kl['std']} ({row.get('kl_adjacent_over_off')} × HER), success "
              f"{row['success_rate']['mean']:.3f}, train {row['train_time_s']['mean']:.0f} s", flush=True)
    print(f"wrote {out}")
    return result


if __name__ == "__main__":
    main()
