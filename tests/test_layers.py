"""The import layers, read from the source (every module's AST; nothing is imported):

- the checkout's ``server/`` is the package ``cpi_cl.server`` (as the wheel installs it), one
  part of :data:`LAYERS` above the library and below the CLI: the library never imports the
  service, not even inside a function (the CLI commands that start or talk to it may), and the
  service never imports the CLI;
- the library's parts import only the parts below them (:data:`LAYERS`, imports inside
  functions included, ``if TYPE_CHECKING:`` blocks excluded): each subpackage's docstring says
  what it may import, and a module outside every part is refused;
- no import cycle among the ``cpi_cl`` modules at module level (the imports that run when a
  module is imported: function bodies and ``if TYPE_CHECKING:`` blocks excluded), nor when the
  imports inside functions count too (a cycle hidden in a function is still a tangle: a module
  that needs its own importer).
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def module_name(path: Path, root: Path) -> str:
    """``cpi_cl/correlation/h5file.py`` -> ``cpi_cl.correlation.h5file`` (packages: their
    ``__init__`` as the package's name)."""
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


#: packages whose sources sit elsewhere in the checkout than their dotted name says
SOURCE_FOLDERS = {"cpi_cl.server": "server"}


def package_folder(root: Path, package: str) -> Path:
    """The folder of ``package`` in the checkout at ``root``."""
    return root / SOURCE_FOLDERS.get(package, Path(*package.split(".")))


def modules(root: Path) -> dict[str, Path]:
    """Every module of ``cpi_cl`` by dotted name, with the packages of :data:`SOURCE_FOLDERS`
    (``server/jobs.py`` is ``cpi_cl.server.jobs``)."""
    found = {module_name(p, root): p for p in sorted((root / "cpi_cl").rglob("*.py"))}
    for package, folder in SOURCE_FOLDERS.items():
        found.update({package + module_name(p, root)[len(folder):]: p
                      for p in sorted((root / folder).rglob("*.py"))})
    return found


def _is_type_checking(node: ast.If) -> bool:
    t = node.test
    return (isinstance(t, ast.Name) and t.id == "TYPE_CHECKING") or (
        isinstance(t, ast.Attribute) and t.attr == "TYPE_CHECKING")


def _walk(body: list[ast.stmt], top_level: bool, typing: bool
          ) -> Iterator[ast.Import | ast.ImportFrom]:
    """The import statements of ``body``: with ``top_level`` only those that run when the
    module is imported (not in functions); with ``typing`` those under ``if TYPE_CHECKING:``
    too (they never run, but still say what a module depends on)."""
    for node in body:
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            yield node
        if top_level and isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
            continue
        if not typing and isinstance(node, ast.If) and _is_type_checking(node):
            yield from _walk(node.orelse, top_level, typing)
            continue
        for field in ("body", "orelse", "finalbody", "handlers", "cases"):
            children = getattr(node, field, None)
            if isinstance(children, list):
                yield from _walk([c for c in children if isinstance(c, ast.AST)], top_level,
                                 typing)


def imported(path: Path, name: str, *, top_level: bool, known: set[str] = frozenset(),
             typing: bool = True) -> set[str]:
    """The dotted modules that ``path`` (module ``name``) imports (``top_level``, ``typing``:
    as for :func:`_walk`). ``from a.b import c`` names ``a.b.c`` when that is a module of
    ``known``, else ``a.b``; relative imports resolved."""
    tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
    is_pkg = path.name == "__init__.py"
    out: set[str] = set()
    for node in _walk(tree.body, top_level, typing):
        if isinstance(node, ast.Import):
            out.update(alias.name for alias in node.names)
            continue
        base = node.module or ""
        if node.level:
            anchor = name.split(".") if is_pkg else name.split(".")[:-1]
            anchor = anchor[: len(anchor) - (node.level - 1)]
            base = ".".join([*anchor, base] if base else anchor)
        for alias in node.names:
            full = f"{base}.{alias.name}"
            out.add(full if full in known else base)
    return out


def _under(target: str, package: str) -> bool:
    return target == package or target.startswith(package + ".")


def module_cycles(root: Path, *, top_level: bool = True) -> list[list[str]]:
    """The import cycles among the ``cpi_cl`` modules (strongly connected components of more
    than one module, or a module importing itself), at module level or (``top_level=False``)
    counting the imports inside functions too."""
    mods = modules(root)
    known = set(mods)
    graph = {n: sorted(t for t in imported(p, n, top_level=top_level, known=known,
                                           typing=False) if t in known)
             for n, p in mods.items()}
    # Tarjan's algorithm, iterative (no recursion limit on deep chains)
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    cycles: list[list[str]] = []
    counter = 0
    for start in graph:
        if start in index:
            continue
        work = [(start, iter(graph[start]))]
        index[start] = low[start] = counter
        counter += 1
        stack.append(start)
        on_stack.add(start)
        while work:
            node, it = work[-1]
            nxt = next(it, None)
            if nxt is not None:
                if nxt not in index:
                    index[nxt] = low[nxt] = counter
                    counter += 1
                    stack.append(nxt)
                    on_stack.add(nxt)
                    work.append((nxt, iter(graph[nxt])))
                elif nxt in on_stack:
                    low[node] = min(low[node], index[nxt])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                comp = []
                while True:
                    m = stack.pop()
                    on_stack.discard(m)
                    comp.append(m)
                    if m == node:
                        break
                if len(comp) > 1 or node in graph[node]:
                    cycles.append(sorted(comp))
    return cycles


#: the library's parts, bottom first: a part may import its own modules and those of the parts
#: on lower rows (the row's order inside a row is no rank: parts of one row never import each
#: other). ``cpi_cl`` alone is the package's face (its errors and version).
LAYERS: list[tuple[str, ...]] = [
    ("cpi_cl.errors",),
    ("cpi_cl", "cpi_cl.extras"),
    ("cpi_cl.system",),
    ("cpi_cl.model",),
    ("cpi_cl.files", "cpi_cl.opencl"),
    ("cpi_cl.engines", "cpi_cl.correlation"),
    ("cpi_cl.volumes",),
    ("cpi_cl.request", "cpi_cl.clients", "cpi_cl.napari"),
    ("cpi_cl.refocus", "cpi_cl.scenes"),
    ("cpi_cl.distributed",),
    ("cpi_cl.server",),
    ("cpi_cl.cli",),
]


def part_of(name: str, layers: list[tuple[str, ...]]) -> tuple[int, str] | None:
    """``(row, part)`` of module ``name`` in ``layers`` (the longest part that holds it)."""
    best = None
    for row, parts in enumerate(layers):
        for part in parts:
            if (name == part or (part != "cpi_cl" and name.startswith(part + "."))) and (
                    best is None or len(part) > len(best[1])):
                best = (row, part)
    return best


def upward_imports(root: Path, layers: list[tuple[str, ...]] = LAYERS) -> list[str]:
    """``module -> target`` for every import of a ``cpi_cl`` module from a part that is not
    below the importer's (imports in functions count; TYPE_CHECKING blocks do not), and
    ``module: in no part`` for a module outside :data:`LAYERS`."""
    mods = modules(root)
    known = set(mods)
    found = []
    for name, path in mods.items():
        here = part_of(name, layers)
        if here is None:
            found.append(f"{name}: in no part of LAYERS")
            continue
        for target in sorted(imported(path, name, top_level=False, known=known,
                                      typing=False)):
            there = part_of(target, layers) if target in known else None
            if there is None or there[1] == here[1]:
                continue
            if there[0] >= here[0]:
                found.append(f"{name} ({here[1]}) -> {target} ({there[1]})")
    return found


def test_each_part_imports_only_the_parts_below_it():
    found = upward_imports(ROOT)
    assert not found, "imports that do not point down the layers:\n" + "\n".join(found)


def test_every_part_says_its_role_and_what_it_may_import():
    for parts in LAYERS:
        for part in parts:
            path = package_folder(ROOT, part)
            init = path / "__init__.py" if path.is_dir() else path.with_suffix(".py")
            doc = ast.get_docstring(ast.parse(init.read_text(encoding="utf-8"))) or ""
            assert doc, f"{init} has no docstring"
            if path.is_dir() and part != "cpi_cl":
                assert "may import" in doc.lower(), f"{init}: say what the part may import"


def test_no_import_cycles_among_library_modules():
    cycles = module_cycles(ROOT)
    assert not cycles, "module-level import cycles:\n" + "\n".join(" <-> ".join(c)
                                                                   for c in cycles)


def test_no_import_cycles_even_inside_functions():
    cycles = module_cycles(ROOT, top_level=False)
    assert not cycles, "import cycles (imports in functions included):\n" + "\n".join(
        " <-> ".join(c) for c in cycles)


def test_the_checks_see_imports_inside_functions_and_cycles(tmp_path):
    """The checks themselves: an import of the service hidden in a function, a relative import
    of the CLI, and a two-module cycle are all found; a TYPE_CHECKING import is no cycle."""
    lib = tmp_path / "cpi_cl"
    (lib / "cli").mkdir(parents=True)
    (tmp_path / "server").mkdir()
    for p in (lib / "__init__.py", lib / "cli" / "__init__.py", lib / "cli" / "options.py",
              tmp_path / "server" / "__init__.py"):
        p.write_text("")
    (lib / "a.py").write_text("import cpi_cl.b\n\ndef f():\n    from cpi_cl.server.x import y\n")
    (lib / "b.py").write_text("from cpi_cl import a\n")
    (lib / "c.py").write_text("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n"
                              "    from cpi_cl import d\n")
    (lib / "d.py").write_text("from cpi_cl.c import TYPE_CHECKING\n")
    (tmp_path / "server" / "p.py").write_text("def g():\n    from ..cli import options\n")
    (tmp_path / "server" / "x.py").write_text("y = 1\n")
    found = upward_imports(tmp_path, layers=[("cpi_cl.a", "cpi_cl.b", "cpi_cl.c", "cpi_cl.d"),
                                             ("cpi_cl.server",), ("cpi_cl.cli",)])
    assert "cpi_cl.a (cpi_cl.a) -> cpi_cl.server.x (cpi_cl.server)" in found
    assert "cpi_cl.server.p (cpi_cl.server) -> cpi_cl.cli.options (cpi_cl.cli)" in found
    assert module_cycles(tmp_path) == [["cpi_cl.a", "cpi_cl.b"]]
    (lib / "b.py").write_text("def h():\n    from cpi_cl import a\n")
    assert module_cycles(tmp_path) == []
    assert module_cycles(tmp_path, top_level=False) == [["cpi_cl.a", "cpi_cl.b"]]
