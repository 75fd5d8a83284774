"""The package's layout: no import cycles among arb4wm's modules."""
from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "arb4wm"


def _modules() -> dict[str, Path]:
    out = {}
    for path in PACKAGE.rglob("*.py"):
        parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def import_graph() -> dict[str, set[str]]:
    """Module -> the arb4wm modules it imports, at the top or inside a function alike (an
    import moved into a function to dodge a cycle is still an edge)."""
    mods = _modules()
    graph: dict[str, set[str]] = {m: set() for m in mods}
    for name, path in mods.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        for node in ast.walk(ast.parse(path.read_text())):
            targets = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = package
                for _ in range(max(node.level - 1, 0)):
                    base = base.rpartition(".")[0]
                module = (f"{base}.{node.module}" if node.module else base) if node.level \
                    else node.module
                # "from pkg import sub" imports the submodule when there is one
                targets = [f"{module}.{a.name}" if f"{module}.{a.name}" in mods else module
                           for a in node.names]
            graph[name] |= {t for t in targets if t in mods and t != name}
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_the_import_graph_finds_a_cycle_when_there_is_one():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_cycle_among_the_packages_modules():
    graph = import_graph()
    assert {"arb4wm.io", "arb4wm.grid", "arb4wm.agents.agent"} <= set(graph)
    assert "arb4wm.io" in graph["arb4wm.train"]  # the graph sees relative imports
    found = cycles(graph)
    assert found == [], "import cycles: " + "; ".join(" <-> ".join(c) for c in found)


def test_no_module_reaches_into_another_modules_private_names():
    """A helper used across modules is public (named without a leading underscore): the
    modules and the notebooks' py:percent sources use no other module's private name."""
    mods = _modules()
    private = {}
    for name, path in mods.items():
        for node in ast.parse(path.read_text()).body:
            if isinstance(node, (ast.FunctionDef, ast.ClassDef)) and node.name.startswith("_") \
                    and not node.name.startswith("__"):
                private.setdefault(node.name, set()).add(path)
    sources = list(mods.values()) + sorted((PACKAGE.parent / "notebooks").glob("*.py"))
    found = []
    for path in sources:
        for node in ast.walk(ast.parse(path.read_text())):
            names = []
            if isinstance(node, ast.ImportFrom):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) \
                    and node.value.id not in ("self", "cls"):
                names = [node.attr]
            found += [f"{path.name}: {n}" for n in names
                      if n in private and path not in private[n]]
    assert found == [], f"private names used across modules: {sorted(set(found))}"


def test_the_repository_speaks_only_of_itself():
    """No tracked text names the work periods the project was built in (an ordinal period,
    "this period's run"): dates and commits say when something happened. The POSIX term for a
    process group of its own (``start_new_...``) is code, not prose."""
    import re
    import subprocess

    root = PACKAGE.parent
    try:
        files = subprocess.run(["git", "ls-files"], cwd=root, capture_output=True, text=True,
                               check=True).stdout.split()
    except (OSError, subprocess.CalledProcessError):  # not a git checkout: the tree as it is
        files = [str(p.relative_to(root)) for p in root.rglob("*") if p.is_file()]
    posix = "start_new_" + "ses" + "sion"
    word = re.compile("ses" + "sion", re.I)
    hits = []
    for name in files:
        path = root / name
        if path.suffix in (".pt", ".npz", ".parquet", ".png", ".pdf", ".gz") or not path.is_file():
            continue
        try:
            text = path.read_text()
        except UnicodeDecodeError:
            continue
        for i, line in enumerate(text.splitlines(), 1):
            if word.search(line.replace(posix, "")):
                hits.append(f"{name}:{i}: {line.strip()[:100]}")
    assert not hits, "\n".join(hits)
