"""The import structure of `platform/` and `models/`: layers only import downwards, no cycle
(lazy imports inside functions included), `models/` knows nothing of `platform/`, readers and
simulators know nothing of `models/`, and reading a config loads no simulator or tracker."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

from platform.paths import PROJECT_ROOT

# Bottom to top (the README's "Layout" section draws the same map). A module may import its
# own layer and the layers below it. Longest prefix wins.
LAYERS: dict[str, int] = {
    "models": 0,
    "platform": 1,  # the stdlib shim (platform/__init__.py)
    "platform.paths": 1, "platform.files": 1, "platform.stats": 1, "platform.tdist": 1, "platform.publish": 1,
    "platform.locks": 1, "platform.video": 1,
    "platform.config": 2,
    "platform.calvin": 3, "platform.cluster": 3,
    "platform.data": 4, "platform.envs": 4,
    "platform.eval": 5,
    "platform.benchmarks": 6,
    "platform.checkpoint": 7, "platform.module": 7, "platform.tracking": 7, "platform.cli": 7,
    "platform.tracking_buffer": 7, "platform.frozen": 7, "platform.ddp": 7, "platform.train_ray": 7,
    "platform.dashboard": 7,
    "platform.train": 8, "platform.evaluate": 8, "platform.collect": 8, "platform.replay": 8,
    "platform.sweep": 9,
    "platform.pipeline": 10,
}
PACKAGES = ("platform", "models")


def _modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for path in sorted((PROJECT_ROOT / pkg).rglob("*.py")):
            parts = list(path.relative_to(PROJECT_ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = path
    return out


MODULES = _modules()


def _resolve(target: str) -> str | None:
    """The project module an import names (a package resolves to its __init__)."""
    while target and target not in MODULES:
        target = target.rpartition(".")[0]
    return target or None


def _imports(name: str, path: Path) -> set[str]:
    """Every project module `name` imports, anywhere in the file (function bodies too)."""
    tree = ast.parse(path.read_text(), str(path))
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")
                anchor = anchor[: len(anchor) - node.level + 1]
                base = ".".join(anchor + ([base] if base else []))
            # `from pkg import sub` imports the submodule when there is one
            targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in MODULES else base for a in node.names]
        else:
            continue
        for target in targets:
            if target.split(".")[0] in PACKAGES:
                resolved = _resolve(target)
                if resolved and resolved != name:
                    found.add(resolved)
    return found


GRAPH = {name: _imports(name, path) for name, path in MODULES.items()}


def _layer(name: str) -> int:
    parts = name.split(".")
    for i in range(len(parts), 0, -1):
        prefix = ".".join(parts[:i])
        if prefix in LAYERS:
            return LAYERS[prefix]
    raise KeyError(name)


def test_every_module_has_a_place_on_the_map():
    unplaced = []
    for name in MODULES:
        try:
            _layer(name)
        except KeyError:
            unplaced.append(name)
    assert not unplaced, f"add these modules to LAYERS (and the README's map): {unplaced}"


def test_layers_only_import_downwards():
    upward = [f"{a} (layer {_layer(a)}) -> {b} (layer {_layer(b)})"
              for a, targets in GRAPH.items() for b in targets if _layer(b) > _layer(a)]
    assert not upward, "imports that reach up a layer:\n" + "\n".join(sorted(upward))


def test_there_is_no_import_cycle():
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    cycles: list[list[str]] = []
    counter = [0]

    def visit(v: str) -> None:  # Tarjan's strongly connected components
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on_stack.add(v)
        for w in sorted(GRAPH[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                cycles.append(sorted(component))

    sys.setrecursionlimit(max(sys.getrecursionlimit(), 10_000))
    for v in sorted(GRAPH):
        if v not in index:
            visit(v)
    assert not cycles, f"import cycles: {cycles}"


def test_models_import_nothing_from_platform_and_readers_nothing_from_models():
    leaks = [f"{a} -> {b}" for a, targets in GRAPH.items() for b in targets
             if (a.startswith("models") and b.startswith("platform"))
             or (a.startswith(("platform.data", "platform.envs")) and b.startswith("models"))]
    assert not leaks, leaks


def test_no_string_dispatch_on_benchmark_names_outside_the_registry():
    """`data.benchmark` / `eval.benchmark` are looked up in platform/benchmarks, nowhere else."""
    offenders = []
    for name, path in MODULES.items():
        if name.startswith(("platform.benchmarks", "platform.config")):
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Compare):
                text = ast.unparse(node)
                if "benchmark" in text and any(isinstance(c, ast.Constant) and isinstance(c.value, str)
                                               for c in [node.left, *node.comparators]):
                    offenders.append(f"{name}: {text}")
    assert not offenders, offenders


@pytest.mark.parametrize("module", ["platform.config", "platform.benchmarks"])
def test_reading_a_config_loads_no_simulator_tracker_or_cluster(module):
    code = (f"import sys, {module}; "
            "print(' '.join(sorted({m.split('.')[0] for m in sys.modules})))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=PROJECT_ROOT, timeout=120)
    assert out.returncode == 0, out.stderr
    loaded = set(out.stdout.split())
    heavy = {"pybullet", "mujoco", "robosuite", "libero", "calvin_env", "ray", "mlflow", "lightning", "h5py"}
    assert not loaded & heavy, loaded & heavy


def test_no_platform_module_is_longer_than_about_400_lines():
    long = {name: n for name, path in MODULES.items()
            if name.startswith("platform") and (n := len(path.read_text().splitlines())) > 420}
    assert not long, long


def _tracked_text_files() -> list[Path]:
    out = subprocess.run(["git", "ls-files", "--cached", "--others", "--exclude-standard"],
                         capture_output=True, text=True, cwd=PROJECT_ROOT, timeout=60).stdout.split()
    return [PROJECT_ROOT / f for f in out
            if f.endswith((".py", ".yaml", ".md", ".toml", ".sh", ".cfg")) and (PROJECT_ROOT / f).is_file()]


def test_no_comment_cites_a_document_outside_the_repository():
    import re

    outside = re.compile(r"(?<![\w/])(calvin\.md|libero\.md|stack\.md|ARCHITECTURE\.md|mdt_reference_impl"
                         r"|mdt_paper\.tex|shared/reference|digest \d|digest mdt)")
    hits = []
    for path in _tracked_text_files():
        rel = path.relative_to(PROJECT_ROOT)
        if rel.parts[0] == "docs" or rel == Path("tests/test_architecture.py"):
            continue
        for n, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
            for m in outside.finditer(line):
                if line[max(0, m.start() - 5):m.start()] != "docs/":
                    hits.append(f"{rel}:{n}: {line.strip()}")
    assert not hits, "\n".join(hits)


def test_every_docs_citation_names_an_existing_heading():
    import re

    heads = {p.relative_to(PROJECT_ROOT).as_posix(): set(re.findall(r"^#+\s*(.+?)\s*$", p.read_text(), re.M))
             for p in (PROJECT_ROOT / "docs").glob("*.md")}
    cited = re.compile(r'(docs/[\w]+\.md),\s+"([^"]+)"')
    bad = []
    for path in _tracked_text_files():
        text = " ".join(line.strip().lstrip("#").strip() for line in path.read_text(errors="replace").splitlines())
        for doc, heading in cited.findall(text):
            if heading not in heads.get(doc, set()):
                bad.append(f"{path.relative_to(PROJECT_ROOT)}: {doc}, {heading!r}")
    assert not bad, "\n".join(bad)
