"""docs/benchmarks.md maps every file in benchmarks/results/ to the command and machine that
made it, and names nothing that is not there; the `gpu.sh` steps the docs name are the
script's own, and each of its steps is in the index."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
INDEX = ROOT / "docs" / "benchmarks.md"
GPU_SH = ROOT / "benchmarks" / "gpu.sh"


def mapped_names(text: str) -> set[str]:
    """The names (paths under results/, a folder ending in /) in the first cell of the tables
    whose header is `| file | ...`."""
    names, in_file_table = set(), False
    for line in text.splitlines():
        if not line.startswith("|"):
            in_file_table = False
            continue
        cells = [c.strip() for c in line.strip().strip("|").split(" | ")]
        if cells[0] == "file":
            in_file_table = True
        elif in_file_table and not set(cells[0]) <= set("-: "):
            names.update(re.findall(r"`([^`]+)`", cells[0]))
    return names


def covered(path: str, names: set[str]) -> bool:
    return path in names or any(n.endswith("/") and path.startswith(n) for n in names)


def gpu_steps() -> set[str]:
    """The step names of gpu.sh's case arms."""
    return set(re.findall(r"^  ([a-z0-9][a-z0-9-]*)\)", GPU_SH.read_text(), flags=re.M))


def test_mapped_names_reads_only_the_file_tables():
    text = "\n".join([
        "| script | question |", "| --- | --- |", "| `soak.py` | memory |", "",
        "| file | machine | made by |", "| --- | --- | --- |",
        "| `a.json`, `a.png` | H200 | `gpu.sh x` with `b.json` in a later cell |",
        "| `runs/r/` | CPU | y |", "", "| `c.json` | not under a file header |",
    ])
    names = mapped_names(text)
    assert names == {"a.json", "a.png", "runs/r/"}
    assert covered("runs/r/config.json", names) and covered("a.png", names)
    assert not covered("runs/rr/config.json", names) and not covered("b.json", names)


def test_every_result_file_is_mapped():
    names = mapped_names(INDEX.read_text())
    files = sorted(p.relative_to(RESULTS).as_posix() for p in RESULTS.rglob("*") if p.is_file())
    assert files, "benchmarks/results/ is empty"
    missing = [f for f in files if not covered(f, names)]
    assert not missing, f"in benchmarks/results/ but not in docs/benchmarks.md: {missing}"


def test_every_mapped_name_exists():
    gone = [n for n in sorted(mapped_names(INDEX.read_text()))
            if not ((RESULTS / n).is_dir() if n.endswith("/") else (RESULTS / n).is_file())]
    assert not gone, f"docs/benchmarks.md names what benchmarks/results/ does not hold: {gone}"


def test_gpu_steps_in_the_docs_are_the_scripts():
    steps = gpu_steps()
    assert {"reach-table", "vvc-ab-1"} <= steps
    docs = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
    named = {(p.name, s) for p in docs for s in re.findall(r"gpu\.sh ([a-z0-9][a-z0-9-]*)", p.read_text())}
    unknown = sorted((f, s) for f, s in named if s not in steps)
    assert not unknown, f"gpu.sh steps the docs name but the script lacks: {unknown}"
    index = INDEX.read_text()
    unlisted = sorted(s for s in steps if f"`{s}`" not in index and f"gpu.sh {s}" not in index)
    assert not unlisted, f"gpu.sh steps docs/benchmarks.md does not list: {unlisted}"


def _layout_diagram() -> str:
    readme = (ROOT / "README.md").read_text()
    return re.search(r"## Layout\n.*?```\n(.*?)```", readme, flags=re.S).group(1)


def test_the_readme_layout_names_every_module_and_only_modules_that_exist():
    """Every module of msr_jax/, its sub-packages and envs/ (a sub-package of envs by its
    folder) is in the README's diagram, and every file or folder it names is in the tree."""
    drawn = set(re.findall(r"[\w]+\.py|[\w]+/", _layout_diagram()))
    pkg_dirs = [ROOT / "msr_jax", *[ROOT / "msr_jax" / d for d in ("agents", "eval", "runner")], ROOT / "envs"]
    modules = {p.name for d in pkg_dirs for p in d.glob("*.py") if p.name != "__init__.py"}
    folders = {f"{p.name}/" for p in (ROOT / "envs").iterdir() if (p / "__init__.py").exists()}
    assert not (modules | folders) - drawn, f"modules the README's layout leaves out: {(modules | folders) - drawn}"
    under = [p for top in ("msr_jax", "envs", "benchmarks") for p in (ROOT / top).rglob("*")]
    tree = ({p.name for p in [*under, *ROOT.glob("*.py")] if p.suffix == ".py"}
            | {f"{p.name}/" for p in [*under, *ROOT.iterdir()] if p.is_dir()})
    assert not drawn - tree, f"the README's layout names what the tree does not hold: {drawn - tree}"


def test_paths_the_readme_names_exist():
    named = set(re.findall(r"`((?:msr_jax|envs|benchmarks|tests|docs)/[\w./]*)`", (ROOT / "README.md").read_text()))
    missing = sorted(p for p in named if not (ROOT / p).exists())
    assert named and not missing, f"the README names paths the tree does not hold: {missing}"
