"""The packages' floors: imports run down, never up and never in a circle.

    benchmarks -> train.py, msr_jax.cli, msr_jax.reproduce -> msr_jax.plan -> msr_jax.experiment, presets
    -> msr_jax.runner
    -> msr_jax.agents, msr_jax.eval -> the pure pieces (msr, distributions, networks, replay) -> envs

Every module under msr_jax/ and envs/ is parsed (not imported) and every import in it counts,
those inside functions included: a function-level import is still an arrow between two files.
And importing changes nothing outside the packages: the XLA:CPU flags come from `envs.setup()`,
which the entry points call first, and the Brax shim from building the Brax adapter.
"""

from __future__ import annotations

import ast
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("msr_jax", "envs")
PURE = {f"msr_jax.{m}" for m in ("msr", "distributions", "networks", "replay", "worst_case")}
CONFIG = {"msr_jax.experiment", "msr_jax.presets", "msr_jax.plan"}
ENTRY = {"msr_jax.cli", "msr_jax.reproduce"}


def _modules() -> dict[str, Path]:
    """Dotted module name -> file, for every module of the packages."""
    out = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            parts = path.relative_to(ROOT).with_suffix("").parts
            out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return out


def _imports(name: str, path: Path, modules) -> set[str]:
    """The dotted names `name` imports anywhere in its file: a module of ours where the name
    is one (`from msr_jax import replay` -> msr_jax.replay), else the module imported from."""
    package = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative: from the package `level - 1` floors up
                base = ".".join(package[: len(package) - node.level + 1] + ([node.module] if node.module else []))
            found.update(f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names)
    return found


MODULES = _modules()
IMPORTS = {name: _imports(name, path, MODULES) for name, path in MODULES.items()}
GRAPH = {name: {m for m in found if m in MODULES and m != name} for name, found in IMPORTS.items()}


def _under(name: str, *prefixes: str) -> bool:
    return any(name == p or name.startswith(p + ".") for p in prefixes)


def _arrows(frm, to) -> list[str]:
    """'a -> b' for every import from a module of `frm` (a predicate) to one `to` names."""
    return sorted(f"{a} -> {b}" for a, found in IMPORTS.items() if frm(a) for b in found if to(b))


def _cycles() -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), each as a list."""
    index, low, stack, on_stack, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(GRAPH[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(GRAPH):
        if v not in index:
            visit(v)
    return out


def test_the_graph_sees_every_module_and_function_level_imports():
    assert {"msr_jax", "msr_jax.msr", "msr_jax.cli", "envs", "envs.core"} <= set(MODULES)
    # `reproduce_command` imports reproduce inside the function
    assert "msr_jax.reproduce" in GRAPH["msr_jax.cli"]


def test_no_module_imports_in_a_circle():
    assert _cycles() == []


def test_envs_never_import_the_learner():
    assert _arrows(lambda a: _under(a, "envs"), lambda b: _under(b, "msr_jax")) == []


def test_the_pure_pieces_import_no_env_and_nothing_above_them():
    assert _arrows(lambda a: a in PURE, lambda b: _under(b, *PACKAGES) and b not in PURE) == []


@pytest.mark.parametrize("floor", ["msr_jax.agents", "msr_jax.eval"])
def test_agents_and_eval_import_nothing_from_the_runner_the_config_or_an_entry_point(floor):
    assert _arrows(lambda a: _under(a, floor), lambda b: _under(b, "msr_jax.runner") or b in CONFIG | ENTRY) == []


def test_the_runner_imports_no_config_and_no_entry_point():
    assert _arrows(lambda a: _under(a, "msr_jax.runner"), lambda b: b in CONFIG | ENTRY) == []


def test_the_config_and_the_plan_import_no_entry_point():
    assert _arrows(lambda a: a in CONFIG, lambda b: b in ENTRY) == []


def test_the_entry_points_import_each_other_only_to_run_one():
    # `msr-reproduce` (msr_jax.cli.reproduce_command) runs reproduce's main; nothing else crosses
    assert _arrows(lambda a: a in ENTRY, lambda b: b in ENTRY) == ["msr_jax.cli -> msr_jax.reproduce"]


def test_nothing_in_the_packages_imports_train_or_benchmarks():
    assert _arrows(lambda a: True, lambda b: _under(b, "train", "benchmarks")) == []


# --------------------------------------------------------------------------- import effects


def _fresh_python(code: str) -> dict:
    """The JSON the last line of `code`'s output holds, run in a new process without XLA_FLAGS."""
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


SHIM = ("device_put_sharded", "device_put_replicated")


def test_importing_the_packages_changes_nothing_outside_them():
    got = _fresh_python(f"""
import json, os, jax
had = [hasattr(jax, n) for n in {SHIM!r}]
import envs, envs.adapters.brax, msr_jax, msr_jax.cli, msr_jax.reproduce, msr_jax.runner.loop, train
from envs import xla_cpu
print(json.dumps({{"flags": os.environ.get("XLA_FLAGS"), "backend": xla_cpu.backend_started(), "had": had,
                  "has": [hasattr(jax, n) for n in {SHIM!r}]}}))
""")
    assert got["flags"] is None and not got["backend"] and got["has"] == got["had"]


def test_setup_sets_the_flags_once_and_the_brax_adapter_brings_its_shim():
    got = _fresh_python(f"""
import json, os, jax, envs
from envs import xla_cpu
first = envs.setup()
flags = os.environ.get("XLA_FLAGS", "")
again = envs.setup()
from envs.adapters.brax import BraxGoalEnv
env = BraxGoalEnv.make("point")  # make_env takes the same step again: nothing to add
print(json.dumps({{"first": first, "again": again, "flags": flags, "same": os.environ.get("XLA_FLAGS", "") == flags,
                  "needed": xla_cpu.needed(), "has": [hasattr(jax, n) for n in {SHIM!r}]}}))
""")
    from envs import xla_cpu

    assert got["first"] and got["again"] and got["same"] and all(got["has"])
    for flag in xla_cpu.FLAGS:
        assert got["flags"].count(flag) == int(got["needed"])


def test_setup_after_jax_started_only_warns():
    got = _fresh_python("""
import json, warnings, jax
jax.numpy.zeros(1).block_until_ready()  # a backend starts before the flags
import envs
from envs import xla_cpu
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    ok = envs.setup()
print(json.dumps({"ok": ok, "needed": xla_cpu.needed(), "warnings": [str(w.message) for w in caught]}))
""")
    if got["needed"]:
        assert not got["ok"] and len(got["warnings"]) == 1 and "envs.setup()" in got["warnings"][0]
    else:
        assert got["ok"] and got["warnings"] == []
