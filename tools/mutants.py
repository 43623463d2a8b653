"""``make mutants``: one-line mutation testing of the numerical core and the service's store.

Each mutant is one line of one file changed (an operator swapped, a comparison flipped, a
constant changed, a call dropped); it is *killed* when the fast test subset of its file fails
(or runs past the per-mutant timeout) and *survives* when every test still passes. Survivors
are printed with their diffs: each is either a missing test or an equivalent mutant.

The mutants are applied in a private copy of the tree (``git archive HEAD`` by default, the
working tree with ``--worktree``) under a temporary folder, never in the checkout itself; the
copy is run with the checkout's interpreter and no bytecode cache, so every run imports the
mutated source. Mutants: the hand-made ones (``HAND``) plus a deterministic sample
of generated ones per file (``--max`` in all, ``--seed``), leaving out the generated mutants
judged equivalent (``EQUIVALENT``, each with its reason).

Usage: ``python tools/mutants.py [--max 40] [--timeout 300] [--worktree] [--list]``.
"""

from __future__ import annotations

import argparse
import ast
import difflib
import io
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import tokenize
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

#: the files under test and the fast test subset that guards each (paths relative to ROOT)
TARGETS: dict[str, list[str]] = {
    "cpi_cl/model/geometry.py": ["tests/test_mutation_gaps.py", "tests/test_geometry.py",
                           "tests/test_physics.py"],
    "cpi_cl/model/sampling.py": ["tests/test_engines.py", "tests/test_physics.py"],
    "cpi_cl/model/optics.py": ["tests/test_mutation_gaps.py", "tests/test_optics_values.py",
                         "tests/test_geometry.py", "tests/test_physics.py"],
    "cpi_cl/correlation/moments.py": ["tests/test_correlation_numerics.py",
                                      "tests/test_correlation_differential.py"],
    "server/tus.py": ["tests/test_mutation_gaps.py", "tests/test_server_tus.py",
                      "tests/test_attack_uploads.py"],
    "server/store.py": ["tests/test_mutation_gaps.py", "tests/test_server_fencing.py",
                        "tests/test_server_api.py", "tests/test_server_tus.py"],
}

#: files whose hand-made mutants run, with the tests that guard them, but that the generated
#: sample leaves out (their fast subsets guard a few behaviours, not the whole file)
HAND_TARGETS: dict[str, list[str]] = {
    "cpi_cl/volumes/results.py": ["tests/test_service_behaviours.py"],
    "server/guard.py": ["tests/test_service_behaviours.py"],
    "server/live/manager.py": ["tests/test_service_behaviours.py", "tests/test_live_quota.py"],
    "cpi_cl/correlation/partial.py": ["tests/test_correlation_behaviours.py"],
    "server/live/moments.py": ["tests/test_correlation_behaviours.py", "tests/test_live_state.py"],
}


@dataclass(frozen=True)
class Hand:
    """A hand-made mutant: the first line of ``file`` holding ``old`` gets ``new`` instead."""

    file: str
    old: str
    new: str
    why: str


#: Hand-made one-line bugs: the 14 of the first audit (the first three are the ones it named),
#: then those of the reliability audit.
HAND = [
    Hand("server/tus.py", 'if offset != up["offset"]:', 'if offset < up["offset"]:',
         "tus: an Upload-Offset ahead of the server's passes (must be 409)"),
    Hand("server/store.py", "(job_id, attempt, worker)).fetchone()", "(job_id, attempt, worker))",
         "fencing: Store.finish without .fetchone(): the fence always passes"),
    Hand("cpi_cl/model/optics.py", "p2_y=sby * p2", "p2_y=sbx * p2",
         "optics: the aperture's p2_y under --flip-b y takes the x sign"),
    Hand("cpi_cl/model/optics.py", "cz = (z - self.zb) / (self.za - self.zb)",
         "cz = (z - self.za) / (self.za - self.zb)",
         "optics: arbitrary-planes c(z) measured from za instead of zb"),
    Hand("cpi_cl/model/optics.py",
         "return self.f / (self.za - self.f), self.f / (self.zb - self.f)",
         "return self.f / (self.za - self.f), self.f / (self.za - self.f)",
         "optics: M_B computed from za"),
    Hand("cpi_cl/model/optics.py", "p1_y=say * p1 if four_d else None",
         "p1_y=sax * p1 if four_d else None",
         "optics: the aperture's p1_y takes the x sign"),
    Hand("cpi_cl/model/geometry.py", "return int(math.floor(v + 0.5))", "return int(math.floor(v))",
         "geometry: round-half-up rounds down"),
    Hand("cpi_cl/model/geometry.py", "n_t = max(1, round_half_up(t_span / dt))",
         "n_t = max(1, round_half_up(t_span / dt) - 1)",
         "geometry: one t sample too few per axis"),
    Hand("cpi_cl/model/sampling.py", "xb = grid.a[1, 0] * x + grid.a[1, 1] * t",
         "xb = grid.a[1, 0] * x - grid.a[1, 1] * t",
         "sampling: detector B's coordinate takes t with the wrong sign"),
    Hand("cpi_cl/correlation/moments.py", "da, db = s2.mean_a - s1.mean_a,",
         "da, db = s1.mean_a - s2.mean_a,",
         "moments: merging two partial states, detector A's mean difference has the wrong sign"),
    Hand("server/tus.py", 'if start + written + len(buf) + len(chunk) > up["length"]:',
         'if start + written + len(buf) > up["length"]:',
         "tus: a body running past Upload-Length is not caught in its last chunk"),
    Hand("server/tus.py", "if check[0].digest() != check[1]:", "if check[0].digest() == check[1]:",
         "tus: Upload-Checksum test inverted"),
    Hand("server/store.py", "if active >= max_active:", "if active > max_active:",
         "store: one job over the per-user limit accepted"),
    Hand("server/store.py", "if busy:", "if not busy:",
         "store: a dataset with running jobs deleted, an idle one kept"),
    # behaviours the reliability audit found unpinned (tests/test_*_behaviours.py pin them)
    Hand("cpi_cl/volumes/results.py", "order.sort(key=lambda k: stack.planes[k].z)",
         "order.sort(key=lambda k: stack.planes[k].z, reverse=True)",
         "results: preview entries in descending z"),
    Hand("server/guard.py", 'self.received += len(message.get("body", b""))',
         'self.received = len(message.get("body", b""))',
         "guard: only the last chunk of a chunked body counted against the limit"),
    Hand("server/live/manager.py", "pending = self._promised(who.user)", "pending = 0",
         "live: the owner's other acquisitions' reservations ignored by the quota"),
    Hand("cpi_cl/correlation/partial.py", "if p.start != acc.stop:",
         "if p.start > acc.stop:", "partials: overlapping frame ranges merged (frames twice)"),
    Hand("server/live/moments.py", "skip = self.n - offset", "skip = 0",
         "live journal: a record straddling the checkpoint replayed whole"),
]

#: Generated mutants that no test can tell from the original, left out of the sample:
#: (file, text in the original line, mutation label, why).
EQUIVALENT = [
    ("cpi_cl/model/optics.py", "zip(zs, alpha, beta, strict=True)", "True -> False",
     "the three lengths are checked just before"),
    ("cpi_cl/model/optics.py", '_finite("z", v)', "call _finite() dropped",
     "every model's coefficients(z) checks z again"),
    ("server/store.py", "check_same_thread=False", "False -> True",
     "each thread opens its own connection (threading.local)"),
    ("server/store.py", "PRAGMA busy_timeout={BUSY_TIMEOUT_MS}", "call c.execute() dropped",
     "sqlite3.connect(timeout=...) sets the same busy timeout"),
    ("cpi_cl/model/sampling.py", "EDGE_TOLERANCE * da.pitch, EDGE_TOLERANCE * db.pitch", "* -> /",
     "the tolerance only widens the candidate t range; the stencil decides what is inside"),
    ("cpi_cl/model/sampling.py", "last = np.floor((t_hi - t0) / grid.dt) + 1", "+ -> -",
     "the one-sample widening of the candidate range; the stencil decides what is inside"),
    ("cpi_cl/model/sampling.py", "first = np.ceil((t_lo - t0) / grid.dt) - 1", "- -> +",
     "the one-sample widening of the candidate range; the stencil decides what is inside"),
    ("cpi_cl/model/sampling.py", "while total > CACHE_NNZ and len(_CACHE) > 1:", "> -> >=",
     "the operator cache's bound: memory use changes, never a result"),
    ("cpi_cl/model/sampling.py", "while total > CACHE_NNZ and len(_CACHE) > 1:", "1 -> 2",
     "the operator cache's bound: memory use changes, never a result"),
    ("cpi_cl/model/sampling.py", "while total > CACHE_NNZ and len(_CACHE) > 1:", "and -> or",
     "the operator cache's bound: memory use changes, never a result"),
    ("cpi_cl/model/sampling.py", "np.all(np.diff(row_ptr) >= 0)", ">= -> >",
     "a stricter check of an operator read from the disk cache only rebuilds it"),
    ("cpi_cl/model/sampling.py", "if n_samples * n_stencil > MAX_AXIS_NNZ:", "> -> >=",
     "an operator of exactly MAX_AXIS_NNZ entries (hundreds of MB) is beyond a unit test"),
]


def equivalent(m: Mutant) -> bool:
    return any(m.file == f and text in m.old and m.label == label
               for f, text, label, _ in EQUIVALENT)


SWAPS = {"==": "!=", "!=": "==", "<": "<=", "<=": "<", ">": ">=", ">=": ">", "+": "-",
         "-": "+", "*": "/", "/": "*", "//": "/", "and": "or", "or": "and", "True": "False",
         "False": "True", "is": "is not", "in": "not in"}


@dataclass(frozen=True)
class Mutant:
    file: str
    line: int  #: 1-based
    old: str
    new: str
    label: str
    hand: bool = False

    def diff(self) -> str:
        return "".join(difflib.unified_diff([self.old + "\n"], [self.new + "\n"],
                                            f"a/{self.file}:{self.line}",
                                            f"b/{self.file}:{self.line}", n=0))


def _compiles(source: str) -> bool:
    try:
        compile(source, "<mutant>", "exec")
    except (SyntaxError, ValueError):
        return False
    return True


def _with_line(source: str, line: int, new: str) -> str:
    lines = source.splitlines(keepends=True)
    lines[line - 1] = new + "\n"
    return "".join(lines)


def generated(file: str, source: str) -> list[Mutant]:
    """Every one-line mutant of ``source`` that still compiles: operator and integer tokens
    swapped, ``.fetchone()``/``.fetchall()`` dropped, single-line call statements deleted.
    Module-level lines (constants, imports) and logging calls are left alone."""
    lines = source.splitlines()
    tree = ast.parse(source)
    inside = set()  # lines inside a function body
    docstrings = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            first = node.body[0]
            start = first.lineno
            if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant) and \
                    isinstance(first.value.value, str):
                docstrings.update(range(first.lineno, first.end_lineno + 1))
            inside.update(range(start, node.end_lineno + 1))
    out: list[Mutant] = []

    def add(line: int, new: str, label: str) -> None:
        old = lines[line - 1]
        m = Mutant(file, line, old, new, label)
        if new != old and line in inside and line not in docstrings and \
                "log." not in old and not equivalent(m) and \
                _compiles(_with_line(source, line, new)):
            out.append(m)

    for tok in tokenize.generate_tokens(io.StringIO(source).readline):
        (row, col), (erow, ecol) = tok.start, tok.end
        if row != erow or row > len(lines):
            continue
        text = lines[row - 1]
        if tok.type in (tokenize.OP, tokenize.NAME) and tok.string in SWAPS:
            new = text[:col] + SWAPS[tok.string] + text[ecol:]
            add(row, new, f"{tok.string} -> {SWAPS[tok.string]}")
        elif tok.type == tokenize.NUMBER:
            try:
                v = ast.literal_eval(tok.string)
            except (ValueError, SyntaxError):
                continue
            if not isinstance(v, int):  # float constants are tolerances, timeouts: mostly
                continue  # equivalent mutants
            repl = {0: "1", 1: "2"}.get(v, str(v + 1))
            add(row, text[:col] + repl + text[ecol:], f"{tok.string} -> {repl}")
    for k, text in enumerate(lines, 1):
        for call in (".fetchone()", ".fetchall()"):
            if call in text:
                add(k, text.replace(call, "", 1), f"{call} dropped")
    for node in ast.walk(tree):
        if isinstance(node, ast.Expr) and isinstance(node.value, ast.Call) and \
                node.lineno == node.end_lineno:
            text = lines[node.lineno - 1]
            func = ast.unparse(node.value.func)
            if func.startswith(("log", "print")):
                continue
            add(node.lineno, text[:node.col_offset] + "pass", f"call {func}() dropped")
    return out


def hand_mutants(tree: Path) -> tuple[list[Mutant], list[str]]:
    found, missing = [], []
    for h in HAND:
        lines = (tree / h.file).read_text().splitlines()
        hit = next((k for k, t in enumerate(lines, 1) if h.old in t), None)
        if hit is None:
            missing.append(f"{h.file}: {h.old!r} not found ({h.why})")
            continue
        old = lines[hit - 1]
        found.append(Mutant(h.file, hit, old, old.replace(h.old, h.new, 1), h.why, hand=True))
    return found, missing


def choose(tree: Path, budget: int, seed: int, files: list[str]) -> tuple[list[Mutant],
                                                                          list[str]]:
    """The hand-made mutants of ``files`` plus an even, seeded sample of generated ones."""
    hand, missing = hand_mutants(tree)
    hand = [m for m in hand if m.file in files]
    left = max(0, budget - len(hand))
    rng = random.Random(seed)
    known = {(m.file, m.line, m.new) for m in hand}
    per = {f: [m for m in generated(f, (tree / f).read_text())
               if (m.file, m.line, m.new) not in known] for f in files if f in TARGETS}
    picked: list[Mutant] = []
    order = list(per)
    while left and any(per.values()):
        for f in order:
            if left and per[f]:
                picked.append(per[f].pop(rng.randrange(len(per[f]))))
                left -= 1
    return hand + picked, missing


def make_copy(dest: Path, worktree: bool) -> None:
    """The tree to mutate: HEAD's files, or the working tree's tracked and untracked files."""
    _copy_files(dest, worktree)
    # the editable install maps cpi_cl.server to the checkout's server/: a link inside the
    # copy's package makes the copy's own server/ the one imported there
    (dest / "cpi_cl" / "server").symlink_to(Path("..") / "server")


def _copy_files(dest: Path, worktree: bool) -> None:
    if worktree:
        names = subprocess.run(["git", "ls-files", "-z", "-co", "--exclude-standard"], cwd=ROOT,
                               capture_output=True, check=True).stdout.split(b"\0")
        for n in filter(None, names):
            src = ROOT / n.decode()
            if src.is_file():
                (dest / n.decode()).parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(src, dest / n.decode())
        return
    archive = subprocess.run(["git", "archive", "HEAD"], cwd=ROOT, capture_output=True,
                             check=True).stdout
    subprocess.run(["tar", "-x", "-C", str(dest)], input=archive, check=True)


def _env() -> dict[str, str]:
    """One fixed test seed (``$CPI_TEST_SEED``, default 2) for every run, so that a mutant is
    killed by the mutation and never by a random draw of the tests' inputs."""
    return {**os.environ, "PYTHONDONTWRITEBYTECODE": "1", "PYTHONHASHSEED": "0",
            "CPI_TEST_SEED": os.environ.get("CPI_TEST_SEED", "2")}


def run_tests(tree: Path, tests: list[str], timeout: float) -> tuple[str, float]:
    """``passed``, ``failed`` or ``timeout`` for the subset, and the seconds it took."""
    t0 = time.monotonic()
    try:
        r = subprocess.run([sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider",
                            "-p", "no:randomly", *[t for t in tests if (tree / t).exists()]],
                           cwd=tree, env=_env(), capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return "timeout", time.monotonic() - t0
    if r.returncode == 0:
        return "passed", time.monotonic() - t0
    if r.returncode in (4, 5):
        raise SystemExit(f"pytest could not run {tests}:\n{r.stdout[-2000:]}{r.stderr[-2000:]}")
    return "failed", time.monotonic() - t0


def check_isolation(tree: Path) -> None:
    """The copy's packages, not the checkout's, must be the ones imported there."""
    r = subprocess.run([sys.executable, "-c", "import cpi_cl, cpi_cl.server, tests; print("
                        "cpi_cl.__file__, cpi_cl.server.__file__, tests.__file__)"], cwd=tree,
                       env=_env(), capture_output=True, text=True, check=True)
    paths = r.stdout.split()
    if not all(Path(p).resolve().is_relative_to(tree.resolve()) for p in paths):
        raise SystemExit(f"the copy imports code from outside it: {paths}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--max", type=int, default=40,
                   help="mutants in all (the hand-made ones of the files always run)")
    p.add_argument("--timeout", type=float, default=300.0, help="seconds per mutant's tests")
    p.add_argument("--seed", type=int, default=10, help="sample of the generated mutants")
    p.add_argument("--worktree", action="store_true",
                   help="mutate a copy of the working tree instead of HEAD")
    p.add_argument("--files", nargs="*", default=[*TARGETS, *HAND_TARGETS],
                   help="target files")
    p.add_argument("--list", action="store_true", help="list the mutants, run nothing")
    p.add_argument("--baseline-only", action="store_true",
                   help="only time each file's unmutated test subset")
    p.add_argument("--json", type=Path, default=None, help="also write the results here")
    args = p.parse_args(argv)
    # a SIGTERM (timeout, kill) unwinds like Ctrl-C: the copy is removed, the test run killed
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    unknown = [f for f in args.files if f not in TARGETS and f not in HAND_TARGETS]
    if unknown:
        p.error(f"no test subset for {unknown}; known: {', '.join(TARGETS)}")
    with tempfile.TemporaryDirectory(prefix="cpi-mutants-") as tmp:
        tree = Path(tmp) / "tree"
        tree.mkdir()
        make_copy(tree, args.worktree)
        mutants, missing = choose(tree, args.max, args.seed, args.files)
        for m in missing:
            print(f"hand-made mutant not applicable: {m}")
        if args.list:
            for m in mutants:
                print(("hand " if m.hand else "gen  ") + f"{m.file}:{m.line}: {m.label}\n"
                      + m.diff())
            return 0
        check_isolation(tree)
        subsets = {f: {**TARGETS, **HAND_TARGETS}[f] for f in args.files}
        for f, tests in subsets.items():
            status, secs = run_tests(tree, tests, args.timeout)
            print(f"baseline {f}: {status} in {secs:.0f} s ({' '.join(tests)})", flush=True)
            if status != "passed":
                raise SystemExit(f"the unmutated tests of {f} do not pass; fix that first")
        if args.baseline_only:
            return 0
        results = []
        for k, m in enumerate(mutants, 1):
            path = tree / m.file
            original = path.read_text()
            path.write_text(_with_line(original, m.line, m.new))
            try:
                status, secs = run_tests(tree, subsets[m.file], args.timeout)
            finally:
                path.write_text(original)
            verdict = "survived" if status == "passed" else "killed"
            results.append({"file": m.file, "line": m.line, "label": m.label, "hand": m.hand,
                            "verdict": verdict, "by": status, "seconds": round(secs, 1),
                            "diff": m.diff()})
            print(f"[{k}/{len(mutants)}] {verdict.upper():8} ({status}, {secs:.0f} s) "
                  f"{'hand' if m.hand else 'gen'} {m.file}:{m.line} {m.label}", flush=True)
    killed = sum(r["verdict"] == "killed" for r in results)
    hand = [r for r in results if r["hand"]]
    print(f"\nmutation score: {killed}/{len(results)} killed "
          f"({100 * killed / max(1, len(results)):.0f} %); hand-made "
          f"{sum(r['verdict'] == 'killed' for r in hand)}/{len(hand)}")
    survivors = [r for r in results if r["verdict"] == "survived"]
    if survivors:
        print("\nsurvivors (a missing test, or an equivalent mutant):")
        for r in survivors:
            print(f"- {r['label']}\n{r['diff']}")
    if args.json is not None:
        args.json.write_text(json.dumps({"killed": killed, "total": len(results),
                                         "results": results}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
