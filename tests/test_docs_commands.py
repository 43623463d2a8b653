"""Every command in README.md and docs/*.md, run as written.

The commands are parsed from the Markdown, not listed here, so an edited document is tested as
it stands. Per document, in one fresh folder and in document order:

* **Shell blocks** (```` ```sh ````, ```` ```bash ````, ```` ```console ````, ```` ```shell ````,
  and unlabelled blocks whose first command is one of ours; in ``console`` blocks only the
  ``$ `` lines): lines joined at a trailing ``\\``,
  a leading ``$ `` prompt dropped. A line whose command (after ``VAR=value`` assignments) is
  ``cpi-cl``, ``make``, ``python``/``python3`` or ``mkdir`` is ours and runs in ``bash`` as
  written, with the test's virtual environment first on PATH and ``HOME`` in the folder; it
  must exit 0 within :data:`COMMAND_TIMEOUT` seconds (small inputs: a documented command that
  needs longer is too heavy to be an example), writing no file over :data:`MAX_FILE_BYTES`.
  Other lines (``dask scheduler``, ``apt-get``,
  ``sinfo``...) are printed as not ours and not run.
* **Synopses**: a line with placeholders (an upper-case word such as ``DATASET`` or ``FILE``,
  ``[optional]`` parts, ``{a,b}`` or ``a|b`` alternatives, ``…``) is not run; the test checks
  that its subcommand and every ``--flag`` exist and that each ``a|b`` list is within the flag's
  choices.
* **Python blocks** (```` ```python ````) run as a script in the folder; they must exit 0.
* **File blocks**: a ``toml``/``yaml``/``json``/``ini`` block whose first line is a comment
  naming a file (``# campaign.toml; ...``) is written to that file, for the commands after it.
* ``make ...`` runs with the repository's Makefile, ``constraints.txt`` and ``.venv`` linked
  into the folder; it is skipped (with the reason) when ``make -n`` shows that it would
  reinstall ``.venv``.
* ``cpi-cl serve ...`` is started in the background as written and waited for (``/livez`` on its
  ``--host``/``--port``); it is stopped at the end of the document. ``cpi-cl token create``
  prints the token on its last line: it is put into ``$TOKEN`` and ``$CPI_CL_TOKEN``.
* Inputs the documents assume the reader has (their own data: ``gamma.npz``, ``cam_a.npy``...)
  are made by :data:`INPUTS`, small, just before the first command that names them when no
  earlier command has written them.

**Markers** (HTML comments, invisible on GitHub), on the lines just before a fenced block:

* ``<!-- not-run: REASON -->``: no command of the block runs; each is printed with the reason;
* ``<!-- not-run "PREFIX": REASON -->``: only the block's commands that start with ``PREFIX``
  are skipped (several such markers may precede one block).

Use them for what cannot run on a test machine: the whole test suite, SLURM, root, other hosts.
Each skipped command is printed with its reason (``pytest -s`` shows them).
"""

from __future__ import annotations

import os
import re
import shlex
import signal
import subprocess
import sys
import time
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
SHELL_LANGS = {"sh", "bash", "console", "shell", "shell-session"}
FILE_LANGS = {"toml", "yaml", "yml", "json", "ini"}
#: programs whose documented lines run (``mkdir``: the folders a later command writes into)
OURS = {"cpi-cl", "make", "python", "python3", "mkdir"}
#: seconds one command may take before it counts as hanging (generous: a loaded 2-core VM)
COMMAND_TIMEOUT = 120
SERVER_WAIT = 120
#: no file a documented command writes may pass this (a runaway example fills no disk)
MAX_FILE_BYTES = 4 << 30

MARKER = re.compile(r"<!--\s*not-run(?:\s+\"(?P<prefix>[^\"]+)\")?\s*:\s*(?P<reason>.*?)\s*-->")
FENCE = re.compile(r"^\s*(?P<fence>`{3,}|~{3,})\s*(?P<lang>[\w+-]*)")
PLACEHOLDER = re.compile(r"[A-Z][A-Z0-9_]{2,}")
ASSIGNMENT = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*=")


@dataclass
class Block:
    """A fenced block: language, lines, the line number of its fence, its markers."""

    lang: str
    lines: list[str]
    line: int
    skip_all: str | None = None
    skip_prefixes: list[tuple[str, str]] = field(default_factory=list)


def parse_blocks(text: str) -> list[Block]:
    """The fenced blocks of a Markdown text with the not-run markers just above each."""
    blocks: list[Block] = []
    lines = text.splitlines()
    i = 0
    while i < len(lines):
        m = FENCE.match(lines[i])
        if not m:
            i += 1
            continue
        fence, start = m.group("fence"), i
        body = []
        i += 1
        while i < len(lines) and not lines[i].strip().startswith(fence):
            body.append(lines[i])
            i += 1
        i += 1
        block = Block(m.group("lang").lower(), body, start + 1)
        j = start - 1
        while j >= 0 and (not lines[j].strip() or MARKER.search(lines[j])):
            for mk in MARKER.finditer(lines[j]):
                if mk.group("prefix"):
                    block.skip_prefixes.append((mk.group("prefix"), mk.group("reason")))
                else:
                    block.skip_all = mk.group("reason")
            j -= 1
        blocks.append(block)
    return blocks


def shell_commands(block: Block) -> list[str]:
    """The command lines of a shell block: continuations joined, prompts dropped. In a
    ``console`` block, or an unlabelled one with ``$ `` prompts, only the prompted lines are
    commands (the rest is their output)."""
    out: list[str] = []
    pending = ""
    prompted = block.lang in ("console", "shell-session") or (block.lang == "" and any(
        ln.lstrip().startswith("$ ") for ln in block.lines))
    for raw in block.lines:
        if prompted and not pending and not raw.lstrip().startswith("$ "):
            continue
        line = raw.rstrip()
        if pending:
            line = pending + " " + line.lstrip()
            pending = ""
        if line.endswith("\\"):
            pending = line[:-1].rstrip()
            continue
        s = line.strip()
        if s.startswith("$ "):
            s = s[2:]
        if out and raw[:1].isspace() and s[:1] in "[-" and s:
            out[-1] += " " + s  # an indented synopsis line continues the one above
        elif s and not s.startswith("#"):
            out.append(s)
    if pending:
        out.append(pending.strip())
    return out


def words(cmd: str) -> list[str]:
    try:
        return shlex.split(cmd, comments=True)
    except ValueError:
        return cmd.split()


def program(cmd: str) -> str:
    """The program a command line runs (after ``VAR=value`` assignments)."""
    for w in words(cmd):
        if not ASSIGNMENT.match(w):
            return Path(w).name if w.endswith(("python", "python3")) else w
    return ""


def is_ours(cmd: str) -> bool:
    return program(cmd) in OURS


def placeholders(cmd: str) -> list[str]:
    """What makes ``cmd`` a synopsis rather than a command (empty: runnable as written)."""
    found = []
    for w in words(cmd):
        if ASSIGNMENT.match(w) and w == words(cmd)[0]:
            continue
        if "$" in w:
            continue
        if any(c in w for c in "[]{}|…") or "..." in w:
            found.append(w)
        elif PLACEHOLDER.search(w):
            found.append(w)
    return found


# --------------------------------------------------------------------------- synopsis check
def _subparser(parser, names: list[str]):
    """The argparse parser of ``cpi-cl NAMES...`` and the number of words it consumed."""
    import argparse

    used = 0
    for name in names:
        subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
        if not subs or name not in subs[0].choices:
            break
        parser = subs[0].choices[name]
        used += 1
    return parser, used


def check_synopsis(cmd: str) -> list[str]:
    """Problems of a ``cpi-cl`` synopsis line: unknown subcommand, flag or choice."""
    from cpi_cl.cli.main import build_parser

    w = [t.strip("[]") for t in words(cmd)]
    w = [t for t in w if t]
    if program(cmd) != "cpi-cl":
        return []
    args = w[w.index("cpi-cl") + 1:] if "cpi-cl" in w else w[1:]
    if not args:
        return []
    if args[0].startswith("-"):
        return []
    parser, used = _subparser(build_parser(args[0]), args[:2])
    if used == 0:
        return [f"no subcommand {args[0]!r}"]
    actions = {s: a for a in parser._actions for s in a.option_strings}
    problems = []
    for k, tok in enumerate(args[used:]):
        if not re.match(r"^--?[A-Za-z]", tok):
            continue
        flag = tok.split("=", 1)[0]
        if flag not in actions:
            problems.append(f"{flag}: no such option of cpi-cl {' '.join(args[:used])}")
            continue
        rest = args[used + k + 1:]
        choices = actions[flag].choices
        if rest and "|" in rest[0] and choices:
            bad = [c for c in rest[0].split("|") if c and c not in choices]
            if bad:
                problems.append(f"{flag} {rest[0]}: {bad} not among {sorted(choices)}")
    return problems


# --------------------------------------------------------------------------- inputs
def _gamma_npz(path: Path) -> None:
    from cpi_cl.files.dataset import save_dataset_npz
    from cpi_cl.scenes.demo import demo_dataset

    save_dataset_npz(path, demo_dataset(16))


def _gamma_h5(path: Path) -> None:
    import h5py

    from cpi_cl.scenes.demo import demo_dataset

    ds = demo_dataset(16)
    from cpi_cl.correlation import correlate_arrays, write_result

    rng = np.random.default_rng(0)
    a = rng.poisson(100, (64, 12, 12)).astype(np.uint16)
    b = rng.poisson(100, (64, 12, 12)).astype(np.uint16)
    res = correlate_arrays(a, b, path="numpy", pitch_a=ds.pitch_a, pitch_b=ds.pitch_b)
    write_result(path, res)
    with h5py.File(path, "r") as f:
        assert "gamma" in f


def _frames(path: Path, shape: tuple[int, ...], seed: int) -> None:
    rng = np.random.default_rng(seed)
    np.save(path, rng.poisson(200, (96, *shape)).astype(np.uint16))


def _run_h5(path: Path) -> None:
    import h5py

    rng = np.random.default_rng(3)
    with h5py.File(path, "w") as f:
        f.create_dataset("entry/data", data=rng.poisson(50, (16, 310, 620)).astype(np.uint16))


def _spad_bin(path: Path) -> None:
    rng = np.random.default_rng(4)
    bits = rng.random((64, 64, 64)) < 0.1  # frames, rows, columns
    path.write_bytes(np.packbits(bits, axis=-1).tobytes())


def _stack_exr(path: Path) -> None:
    from cpi_cl.refocus import refocus_stack
    from cpi_cl.scenes.demo import demo_dataset, demo_plan
    from cpi_cl.volumes.outputs import write_stack

    plan = demo_plan(np.array([193.0, 196.0, 199.0]))
    write_stack(path, refocus_stack(demo_dataset(16), plan, "opencl"))


def _dataset_h5(path: Path) -> None:
    import h5py

    from cpi_cl.scenes.demo import demo_dataset

    ds = demo_dataset(16)
    with h5py.File(path, "w") as f:
        f["gamma"] = ds.gamma
        f["pitch_a"], f["pitch_b"] = ds.pitch_a, ds.pitch_b
        f.attrs["unit"] = "mm"


#: files the documents assume the reader has (their own data), made small when first named
INPUTS = {
    "gamma.npz": _gamma_npz,
    "gamma.h5": _gamma_h5,
    "cam_a.npy": lambda p: _frames(p, (16, 16), 1),
    "cam_b.npy": lambda p: _frames(p, (16, 16), 2),
    "run.h5": _run_h5,
    "spad.bin": _spad_bin,
    "stack.exr": _stack_exr,
    "scans/a.npz": _gamma_npz,
    "scans/b.h5": _dataset_h5,
    "scans/c.npz": _gamma_npz,
    "old.h5": _dataset_h5,
}


def cli_outputs(cmd: str) -> set[str]:
    """The files a ``cpi-cl`` command line writes: the values of its options and positionals
    whose name says output (``-o/--output``, ``--out``, rechunk's ``OUT``), from its parser."""
    import contextlib
    import io

    from cpi_cl.cli.main import build_parser

    w = words(cmd)
    if program(cmd) != "cpi-cl" or "cpi-cl" not in w:
        return set()
    args = w[w.index("cpi-cl") + 1:]
    try:
        with contextlib.redirect_stderr(io.StringIO()), contextlib.redirect_stdout(io.StringIO()):
            ns, _ = build_parser(args[0] if args else None).parse_known_args(args)
    except SystemExit:
        return set()
    return {str(v) for k, v in vars(ns).items() if "out" in k and isinstance(v, (str, Path))}


def writes(text: str, name: str) -> bool:
    """Whether ``text`` writes the file ``name`` (``-o NAME``, an output argument of a cpi-cl
    line, ``write_...("NAME"`` in Python)."""
    if re.search(rf"((-o|--out|--output)[ =]|write\w*\(\s*[\"']){re.escape(name)}", text):
        return True
    return "\n" not in text and name in cli_outputs(text)


def provide_inputs(text: str, folder: Path, made_before: set[str] | None = None) -> list[str]:
    """Make the :data:`INPUTS` that ``text`` (a command, a script, or a file it names) reads
    and that do not exist yet; an input that ``text`` writes is left alone, and a stand-in this
    test made earlier (``made_before``) is removed for it, so that the command makes its own."""
    made = []
    for name in sorted(made_before or ()):
        if writes(text, name) and (folder / name).exists():
            (folder / name).unlink()
            made_before.discard(name)
    seen = [text]
    for tok in words(text) if "\n" not in text else []:
        p = folder / tok
        if tok.endswith((".toml", ".yaml", ".yml", ".json")) and p.is_file():
            seen.append(p.read_text())
    blob = "\n".join(seen)
    for name, make in INPUTS.items():
        if (folder / name).exists():
            continue
        if not re.search(rf"(?<![\w./-]){re.escape(name)}(?![\w-])", blob):
            continue
        if writes(blob, name):
            continue
        (folder / name).parent.mkdir(parents=True, exist_ok=True)
        make(folder / name)
        made.append(name)
    return made


# --------------------------------------------------------------------------- running
@dataclass
class Session:
    """One document's run: its folder, environment, servers, and the report."""

    folder: Path
    env: dict
    servers: list[subprocess.Popen] = field(default_factory=list)
    made: set[str] = field(default_factory=set)
    report: list[str] = field(default_factory=list)
    failures: list[str] = field(default_factory=list)

    def log(self, text: str) -> None:
        print(text, flush=True)
        self.report.append(text)

    def fail(self, where: str, what: str) -> None:
        self.failures.append(f"{where}: {what}")
        self.log(f"FAIL  {where}: {what}")

    def stop(self) -> None:
        for proc in self.servers:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGTERM)
                try:
                    proc.wait(timeout=60)
                except subprocess.TimeoutExpired:
                    os.killpg(proc.pid, signal.SIGKILL)
                    proc.wait(timeout=60)


def make_session(tmp_path: Path) -> Session:
    env = dict(os.environ)
    home = tmp_path / "home"
    home.mkdir()
    env.update(HOME=str(home), XDG_CACHE_HOME=str(home / ".cache"),
               XDG_DATA_HOME=str(home / ".local" / "share"),
               PATH=f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}",
               PYTHONPATH=str(ROOT), PYTHONUNBUFFERED="1", CPI_CL_DOCS_TEST="1")
    env.pop("CPI_CL_DATA_DIR", None)
    work = tmp_path / "work"
    work.mkdir()
    # `make` targets run from the repository's Makefile and virtual environment, as written
    for name in ("Makefile", "pyproject.toml", "constraints.txt", ".venv"):
        if (ROOT / name).exists():
            (work / name).symlink_to(ROOT / name)
    return Session(work, env)


def _host_port(cmd: str) -> tuple[str, int]:
    w = words(cmd)
    host, port = "127.0.0.1", 8765
    for k, tok in enumerate(w):
        if tok == "--host" and k + 1 < len(w):
            host = w[k + 1]
        elif tok.startswith("--host="):
            host = tok.split("=", 1)[1]
        elif tok == "--port" and k + 1 < len(w):
            port = int(w[k + 1])
        elif tok.startswith("--port="):
            port = int(tok.split("=", 1)[1])
    return host, port


def _answers(url: str) -> bool:
    try:
        with urllib.request.urlopen(url, timeout=5) as r:
            return r.status == 200
    except OSError:
        return False


def start_server(s: Session, cmd: str, where: str) -> None:
    host, port = _host_port(cmd)
    url = f"http://{host}:{port}/livez"
    if _answers(url):
        s.fail(where, f"something already answers on {host}:{port}; cannot start {cmd!r}")
        return
    log = open(s.folder / f"server-{port}.log", "wb")  # noqa: SIM115 - lives with the server
    proc = subprocess.Popen(["bash", "-c", f"exec {cmd}"], cwd=s.folder, env=s.env,
                            stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
                            preexec_fn=_limit_files)
    s.servers.append(proc)
    deadline = time.monotonic() + SERVER_WAIT
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            tail = (s.folder / f"server-{port}.log").read_text(errors="replace")[-2000:]
            s.fail(where, f"{cmd!r} exited with {proc.returncode}:\n{tail}")
            return
        if _answers(url):
            s.log(f"RUN   {where}: {cmd}  (serving on {host}:{port})")
            return
        time.sleep(0.5)
    s.fail(where, f"{cmd!r} did not answer {url} within {SERVER_WAIT} s")


def _limit_files() -> None:
    import resource

    resource.setrlimit(resource.RLIMIT_FSIZE, (MAX_FILE_BYTES, MAX_FILE_BYTES))


def run_bounded(argv: list[str], s: Session) -> subprocess.CompletedProcess | None:
    """Run ``argv`` in the session's folder, in its own process group; None (and the group
    killed) past :data:`COMMAND_TIMEOUT`."""
    proc = subprocess.Popen(argv, cwd=s.folder, env=s.env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, stdin=subprocess.DEVNULL, text=True,
                            start_new_session=True, preexec_fn=_limit_files)
    try:
        out, err = proc.communicate(timeout=COMMAND_TIMEOUT)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate(timeout=60)
        return None
    return subprocess.CompletedProcess(argv, proc.returncode, out, err)


def run_shell(s: Session, cmd: str, where: str) -> None:
    made = provide_inputs(cmd, s.folder, s.made)
    s.made.update(made)
    if made:
        s.log(f"      (inputs the text assumes, made small: {', '.join(made)})")
    w = words(cmd)
    if program(cmd) == "cpi-cl" and "serve" in w[:3]:
        start_server(s, cmd, where)
        return
    if program(cmd) == "make":
        # the Makefile (re)installs .venv when pyproject.toml is newer than its stamp: never
        # from a test (that would point the shared editable install at this temporary folder)
        dry = run_bounded(["bash", "-c", cmd.split("#")[0].replace("make", "make -n", 1)], s)
        if dry is not None and re.search(r"pip install|-m venv", dry.stdout):
            s.log(f"SKIP  {where}: {cmd}  -- .venv is older than pyproject.toml: make would "
                  "reinstall it (run it by hand)")
            return
    t0 = time.monotonic()
    res = run_bounded(["bash", "-c", cmd], s)
    if res is None:
        s.fail(where, f"{cmd!r} ran past {COMMAND_TIMEOUT} s (stopped)")
        return
    dt = time.monotonic() - t0
    if res.returncode != 0:
        tail = (res.stdout[-1500:] + "\n" + res.stderr[-2500:]).strip()
        s.fail(where, f"{cmd!r} exited with {res.returncode}:\n{tail}")
        return
    s.log(f"RUN   {where}: {cmd}  (ok, {dt:.1f} s)")
    if program(cmd) == "cpi-cl" and w[1:3] == ["token", "create"]:
        lines = res.stdout.strip().splitlines()
        if lines:
            s.env["TOKEN"] = s.env["CPI_CL_TOKEN"] = lines[-1].strip()


def run_python(s: Session, code: str, where: str, k: int) -> None:
    made = provide_inputs(code, s.folder, s.made)
    s.made.update(made)
    if made:
        s.log(f"      (inputs the text assumes, made small: {', '.join(made)})")
    script = s.folder / f"_block_{k}.py"
    script.write_text(code + "\n")
    t0 = time.monotonic()
    res = run_bounded([sys.executable, script.name], s)
    if res is None:
        s.fail(where, f"python block ran past {COMMAND_TIMEOUT} s (stopped)")
        return
    if res.returncode != 0:
        s.fail(where, f"python block exited with {res.returncode}:\n{res.stderr[-2500:]}")
        return
    s.log(f"RUN   {where}: python block  (ok, {time.monotonic() - t0:.1f} s)")


def file_block_name(block: Block) -> str | None:
    if block.lang not in FILE_LANGS or not block.lines:
        return None
    m = re.match(r"^\s*(?:#|//)\s*([\w./-]+\.(?:toml|ya?ml|json|ini|conf))\b", block.lines[0])
    return m.group(1) if m else None


def first_command_is_ours(block: Block) -> bool:
    cmds = shell_commands(block)
    return bool(cmds) and is_ours(cmds[0])


def run_document(doc: Path, s: Session) -> None:
    rel = doc.relative_to(ROOT).as_posix() if doc.is_relative_to(ROOT) else doc.name
    for k, block in enumerate(parse_blocks(doc.read_text())):
        where = f"{rel}:{block.line}"
        name = file_block_name(block)
        if name:
            (s.folder / name).parent.mkdir(parents=True, exist_ok=True)
            (s.folder / name).write_text("\n".join(block.lines) + "\n")
            s.log(f"FILE  {where}: wrote {name}")
            continue
        if block.lang == "python":
            if block.skip_all is not None:
                s.log(f"SKIP  {where}: python block: {block.skip_all}")
            else:
                run_python(s, "\n".join(block.lines), where, k)
            continue
        if not (block.lang in SHELL_LANGS or (block.lang == "" and first_command_is_ours(block))):
            continue
        for cmd in shell_commands(block):
            reason = block.skip_all
            for prefix, why in block.skip_prefixes:
                if cmd.startswith(prefix):
                    reason = why
            if reason is not None:
                s.log(f"SKIP  {where}: {cmd}  -- {reason}")
            elif not is_ours(cmd):
                s.log(f"NOT   {where}: {cmd}  -- not a cpi-cl, make, python or mkdir command")
            elif placeholders(cmd):
                problems = check_synopsis(cmd)
                if problems:
                    s.fail(where, f"synopsis {cmd!r}: " + "; ".join(problems))
                else:
                    s.log(f"SYN   {where}: {cmd}  -- synopsis (placeholders "
                          f"{' '.join(placeholders(cmd)[:3])}...): options checked")
            else:
                run_shell(s, cmd, where)


@pytest.mark.parametrize("doc", DOCS, ids=[d.relative_to(ROOT).as_posix() for d in DOCS])
def test_documented_commands_run_as_written(doc, tmp_path):
    if os.environ.get("CPI_CL_DOCS_TEST"):
        pytest.skip("inside a documented command run by this test (make test): not again")
    s = make_session(tmp_path)
    t0 = time.monotonic()
    try:
        run_document(doc, s)
    finally:
        s.stop()
    s.log(f"{doc.name}: {len(s.failures)} failed, {time.monotonic() - t0:.0f} s")
    assert not s.failures, "\n\n".join(s.failures)


# --------------------------------------------------------------------------- the parser itself
def test_the_extraction_rules():
    text = "\n".join([
        "```sh", "cpi-cl demo --size 8   # a comment", "$ cpi-cl devices \\", "    --json",
        "dask scheduler", "```", "",
        "<!-- not-run: needs SLURM -->", "```bash", "cpi-cl batch m.toml --slurm", "```",
        '<!-- not-run "make test": the whole suite -->', "```sh", "make test", "make lint",
        "```", "```toml", "# campaign.toml; a manifest", "x = 1", "```",
    ])
    blocks = parse_blocks(text)
    assert [b.lang for b in blocks] == ["sh", "bash", "sh", "toml"]
    assert shell_commands(Block("", ["cpi-cl refocus D -o O", "    [--json]"], 1)) == [
        "cpi-cl refocus D -o O [--json]"]
    assert shell_commands(Block("console", ["$ cpi-cl devices \\", "  --json", "{\"a\": 1}",
                                            "$ cpi-cl demo"], 1)) == [
        "cpi-cl devices --json", "cpi-cl demo"]
    assert shell_commands(blocks[0]) == ["cpi-cl demo --size 8   # a comment",
                                         "cpi-cl devices --json", "dask scheduler"]
    assert [is_ours(c) for c in shell_commands(blocks[0])] == [True, True, False]
    assert blocks[1].skip_all == "needs SLURM"
    assert blocks[2].skip_prefixes == [("make test", "the whole suite")]
    assert file_block_name(blocks[3]) == "campaign.toml"
    assert placeholders("cpi-cl info FILE  # describe") == ["FILE"]
    assert placeholders("cpi-cl submit g.npz --token \"$TOKEN\"") == []
    assert placeholders("PYOPENCL_CTX=0:0 cpi-cl devices") == []
    assert placeholders("cpi-cl refocus D -o OUT.{npz,exr} [--json]")
    assert check_synopsis("cpi-cl refocus DATASET -o OUT.npz [--no-such-flag]")
    assert check_synopsis("cpi-cl refocus DATASET --engine opencl|cuda")
    assert not check_synopsis("cpi-cl refocus DATASET -o OUT.npz [--engine opencl|reference]")
    assert check_synopsis("cpi-cl nosuchcommand FILE") == ["no subcommand 'nosuchcommand'"]


def test_a_broken_command_fails_the_document(tmp_path):
    """The runner itself: a command that exits non-zero, a synopsis with an unknown flag and a
    failing Python block are failures; markers skip; a working command passes."""
    doc = tmp_path / "broken.md"
    doc.write_text("\n".join([
        "```sh", "cpi-cl devices --json", "cpi-cl info --no-such-flag x.npz", "```",
        "```", "cpi-cl refocus DATASET -o OUT.npz [--no-such-flag]", "```",
        "```python", "raise SystemExit(3)", "```",
        "<!-- not-run: would fail -->", "```sh", "cpi-cl no-such-command", "```",
        '<!-- not-run "cpi-cl info": would fail -->', "```sh", "cpi-cl info nothing.npz",
        "mkdir -p made", "```",
    ]) + "\n")
    (tmp_path / "run").mkdir()
    s = make_session(tmp_path / "run")
    try:
        run_document(doc, s)
    finally:
        s.stop()
    assert len(s.failures) == 3, s.failures
    assert "--no-such-flag" in s.failures[0] and "exited with 2" in s.failures[0]
    assert "no such option" in s.failures[1]
    assert "python block exited with 3" in s.failures[2]
    assert sum(line.startswith("SKIP") for line in s.report) == 2
    assert (s.folder / "made").is_dir()


def test_make_that_would_reinstall_is_skipped(tmp_path):
    doc = tmp_path / "make.md"
    doc.write_text("```sh\nmake demo\nmake other\n```\n")
    (tmp_path / "run").mkdir()
    s = make_session(tmp_path / "run")
    for name in ("Makefile", "pyproject.toml", ".venv"):
        (s.folder / name).unlink(missing_ok=True)
    (s.folder / "Makefile").write_text(
        "demo: stamp\n\techo demo ran\nstamp: dep\n\tpython -m pip install nothing\n"
        "other:\n\ttouch other-ran\n")
    (s.folder / "stamp").touch()
    time.sleep(0.05)
    (s.folder / "dep").touch()  # newer than the stamp: make would "reinstall"
    run_document(doc, s)
    assert not s.failures, s.failures
    assert any(line.startswith("SKIP") and "reinstall" in line for line in s.report)
    assert (s.folder / "other-ran").exists()
