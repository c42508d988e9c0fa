"""Rerun every committed result under docs/figures from the command recorded beside it, and report
which numbers moved and by how much.

    python -m experiments.regenerate [--list] [--only PATTERN ...] [--work DIR] [--replace]
                                     [--rtol R] [--figures DIR] [--root DIR] [--top N] [--show-output]

Discovery. A folder (or, at the top of docs/figures, a file) is a result when it records its
command, found in this order:

* ``manifest.json`` with a ``command`` field (every study writes one, ``experiments._cli.finish``);
* any other JSON file whose top-level ``command`` is a ``python -m`` command line (pareto.json,
  seeds.json, scaling.json, and the single-file benchmarks at the top of docs/figures:
  benchmark.json, profile.json, ...);
* a Markdown file whose first line is ``# python -m ...`` (tuning_seeds' seeds.md) or that holds a
  line ``Command: `python -m ...``` (``python -m tuning``'s report.md, ablation.md).

A command whose output flag is ``--json`` (the benchmarks) makes a file result: the JSON file that
records it; a command whose output flag is ``--out`` makes a folder result: the folder that holds
the record, with every file under it. A manifest.json in the folder a command names with a second
output flag (``--docs-dir``: reproduce_paper's small figures and claims tables at the top of
docs/figures) makes a file result of itself and the files it lists. A folder inside a result that
records a command but has no manifest.json is a subrun of the enclosing result (tuning_seeds'
seed_K, made by the parent command): only the parent is rerun. A folder inside a result with its
own manifest.json (admissible/robustness) is a result of its own. Everything under docs/figures
that belongs to no result is listed as "no recorded command", never guessed. Files git ignores
(checkpoint.npz, chunks/) are left out of both.

Rerun. Each command runs in ``--root`` (the repository) with its output flag (``--out`` or
``--json``, read from the command or, where the command leaves it to the default, from the
module's source: ``add_argument`` or the kit's ``out_flag`` / ``json_flag``) pointed at a scratch
path under ``--work`` (default a new folder under results/regenerate/), and a second output folder
(``--docs-dir``) at a folder inside that scratch path, never at the committed files; flags after a
``--`` (passed on to subruns) are left alone, and the other paths of the command (inputs such as
``--gains docs/figures/...``) are kept, so a command reads the committed inputs; results whose
command reads another result's files run after it. Every JSON file of the old result is then
compared with the new one leaf by leaf: numbers (absolute and relative difference), other values,
keys missing from or new in the new file; other files bit for bit. The scratch path in the new
files (the command they record) is first written back to the recorded output path, so a report.md
that only records its command is identical. Numbers under a key naming a wall-clock or compile
time (``wall``, ``compile``, ``step_time``, ``per_step``) are reported apart and do not make a result "moved"
(nor, with ``--rtol R``, numbers whose relative change is at most R; they are still listed). A
result is *identical* when nothing else differs, *moved* otherwise, *failed* when its command
exits non-zero (its exit status and the tail of its stderr are reported and the next command
runs).

Writes WORK/regenerate.json (every difference) and WORK/regenerate.md (per result, the numbers
that moved, largest relative change first; a summary line), rewritten atomically after every
result, so an interrupted run (Ctrl-C, exit status 130) keeps its report; each command's stdout
and stderr go to WORK/runs/K-NAME.stdout/.stderr. ``--replace`` copies the new files of a result
that ran over its committed ones (only the files the committed result has, the scratch path
written back to the recorded one); later commands then read the replaced inputs. ``--list``
prints the results, their commands and the wall time they recorded, and runs nothing.
Exit status: 0 when every command ran, 1 when one failed, 2 bad flags, 130 interrupted.
"""
from __future__ import annotations

import argparse
import fnmatch
import json
import math
import os
import re
import shlex
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Callable, NamedTuple

from experiments._cli import command_line
from scvjax.outputs import write_atomic, write_json

REPO = Path(__file__).resolve().parents[1]
FILE_FLAGS = ("--json",)  # output flags that name a file
DIR_FLAGS = ("--out",)  # output flags that name a folder
OUT_FLAGS = DIR_FLAGS + FILE_FLAGS
# second output folders a command may name besides its output (reproduce_paper --docs-dir): a rerun
# writes them into the scratch folder too, never over the committed files; a manifest.json in such a
# folder records the files the command wrote there (a result of kind "file" whose files it lists)
EXTRA_DIR_FLAGS = ("--docs-dir",)
TIMING_KEYS = ("wall", "compile", "step_time", "per_step")  # a number under a key holding one of these is a timing
_MD_HEAD = re.compile(r"^#\s*(python3?\s+-m\s+\S.*?)\s*$")
_MD_LINE = re.compile(r"^Command:\s*`(python3?\s+-m\s+[^`]+)`")
_ENV = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*=")
LIST_CAP = 500  # moved leaves kept per file in regenerate.json (the counts are always complete)


class Record(NamedTuple):
    """One result under docs/figures and the command that made it."""
    name: str  # path relative to the figures folder (a folder, or a file for kind "file")
    kind: str  # "dir" or "file"
    command: str  # as recorded
    source: str  # the file (relative to the figures folder) that records it
    files: tuple  # the result's files, relative to the result's folder (a file result: its own name)
    subruns: int  # folders inside made by this command (not rerun on their own)
    flag: str | None  # the output flag (--out / --json), None when the module has none
    recorded_out: str | None  # the output path the command names (None: the module's default)
    default_out: str | None  # the module's default for the output flag, where its source states one
    cost_s: float | None  # wall time recorded by the result's JSON files
    deps: tuple  # names of results whose files the command reads
    notes: tuple  # warnings for the listing and the report
    via: str | None = None  # the second output flag (EXTRA_DIR_FLAGS) that wrote the result's folder


class Unrecorded(NamedTuple):
    name: str  # folder (with a trailing /) or file, relative to the figures folder
    files: int


class Discovery(NamedTuple):
    records: tuple
    unrecorded: tuple


class Leaf(NamedTuple):
    path: str
    old: object
    new: object
    abs_diff: float | None
    rel_diff: float | None  # inf when the old number is 0
    timing: bool


class FileDiff(NamedTuple):
    file: str
    status: str  # identical | moved | missing (not in the new output) | unreadable | differs
    compared: int  # numbers compared (JSON), 0 otherwise
    moved: tuple  # Leaf, numbers that changed, largest relative change first
    changed: tuple  # Leaf, other values that changed (strings, booleans, number <-> null)
    missing_keys: tuple
    new_keys: tuple
    note: str = ""


class RunResult(NamedTuple):
    rc: int
    wall_s: float
    stderr_tail: str


class Outcome(NamedTuple):
    name: str
    command: str
    run_command: str
    status: str  # identical | moved | failed | interrupted | not run
    rc: int | None
    wall_s: float | None
    recorded_wall_s: float | None
    stderr_tail: str
    files: tuple  # FileDiff
    new_files: tuple  # files the rerun wrote that the committed result lacks
    replaced: tuple  # files --replace wrote over the committed result
    scratch: str


# ---------------------------------------------------------------- commands


def split_command(command: str):
    """(environment assignments, module, arguments) of ``[VAR=x ...] python -m MODULE ARGS``;
    ValueError for any other form."""
    tokens = shlex.split(command)
    env = {}
    while tokens and _ENV.match(tokens[0]):
        k, v = tokens.pop(0).split("=", 1)
        env[k] = v
    if len(tokens) < 3 or not re.fullmatch(r"python3?", Path(tokens[0]).name) or tokens[1] != "-m":
        raise ValueError(f"not a 'python -m MODULE ...' command: {command!r}")
    return env, tokens[2], tokens[3:]


def _own(args):
    """The arguments before the first ``--`` (those after it are passed on by the command)."""
    return args[:args.index("--")] if "--" in args else list(args)


def flag_value(args, flag: str):
    """The value of ``flag`` (``--flag X`` or ``--flag=X``) before any ``--``, else None."""
    own = _own(args)
    for i, a in enumerate(own):
        if a == flag and i + 1 < len(own):
            return own[i + 1]
        if a.startswith(flag + "="):
            return a[len(flag) + 1:]
    return None


def redirect(args, flag: str, target: str):
    """``args`` with ``flag``'s value (before any ``--``) replaced by ``target``, or the flag added
    before the ``--`` when the command leaves it to the default."""
    own, rest = _own(args), list(args[len(_own(args)):])
    out, found, skip = [], False, False
    for i, a in enumerate(own):
        if skip:
            skip = False
            continue
        if a == flag and i + 1 < len(own):
            out += [flag, target]
            found = skip = True
        elif a.startswith(flag + "="):
            out.append(f"{flag}={target}")
            found = True
        else:
            out.append(a)
    if not found:
        out += [flag, target]
    return out + rest


def extra_outputs(args) -> dict:
    """{flag: value} of the second output folders (``EXTRA_DIR_FLAGS``) the command names."""
    return {f: v for f in EXTRA_DIR_FLAGS if (v := flag_value(args, f)) is not None}


def manifest_files(path: Path) -> list:
    """The ``files`` a manifest.json lists (names relative to its folder), [] when unreadable."""
    try:
        files = json.loads(path.read_text()).get("files")
    except (OSError, ValueError, UnicodeDecodeError, AttributeError):
        return []
    return [f for f in files if isinstance(f, str)] if isinstance(files, list) else []


def module_source(module: str, root: Path):
    """The source file of ``module`` (``a.b`` -> a/b.py or a/b/__main__.py) under ``root`` or a
    sys.path folder, found without importing anything; None when none is found."""
    parts = module.split(".")
    for base in [root, *(Path(p) for p in sys.path if p)]:
        for cand in (base.joinpath(*parts).with_suffix(".py"), base.joinpath(*parts, "__main__.py")):
            if cand.is_file():
                return cand
    return None


def output_flag(args, source_text: str | None):
    """(flag, default) of the command's output: the output flag the command uses, else the one the
    module's source declares (``--out`` before ``--json``), with ``add_argument("--out", ...,
    default=...)`` or the CLI kit's ``out_flag("DEFAULT", ...)`` / ``json_flag("DEFAULT", ...)``
    (``experiments._cli``); (None, None) when there is none."""
    declared = {}
    text = source_text or ""
    for m in re.finditer(r"add_argument\(\s*[\"'](--[\w-]+)[\"']([^\n]*)", text):
        if m.group(1) in OUT_FLAGS:
            d = re.search(r"default\s*=\s*(?:Path\()?\s*[\"']([^\"']+)[\"']", m.group(2))
            declared.setdefault(m.group(1), d.group(1) if d else None)
    for m in re.finditer(r"\b(out|json)_flag\(\s*(?:default\s*=\s*)?(?:Path\(\s*)?(?:[\"']([^\"']+)[\"'])?", text):
        declared.setdefault(f"--{m.group(1)}", m.group(2))
    for f in OUT_FLAGS:
        if flag_value(args, f) is not None:
            return f, declared.get(f)
    for f in OUT_FLAGS:
        if f in declared:
            return f, declared[f]
    return None, None


# ---------------------------------------------------------------- discovery


def command_in_json(path: Path):
    """The top-level ``command`` of a JSON file when it is a ``python -m`` command line, else None."""
    try:
        obj = json.loads(path.read_text())
    except (OSError, ValueError, UnicodeDecodeError):
        return None
    c = obj.get("command") if isinstance(obj, dict) else None
    if isinstance(c, str):
        try:
            split_command(c)
            return c
        except ValueError:
            return None
    return None


def command_in_markdown(path: Path):
    """The command a Markdown file records: a first line ``# python -m ...`` or a line
    ``Command: `python -m ...``` among its first 20; else None."""
    try:
        lines = path.read_text().splitlines()[:20]
    except (OSError, UnicodeDecodeError):
        return None
    found = [m.group(1).strip() for m in [_MD_HEAD.match(lines[0]) if lines else None] if m]
    found += [m.group(1).strip() for m in map(_MD_LINE.match, lines) if m]
    for c in found:
        try:
            split_command(c)
            return c
        except ValueError:
            continue
    return None


def recorded_commands(folder: Path):
    """[(file name, command)] recorded by the files directly in ``folder``: manifest.json first,
    then the other JSON files, then Markdown, each group by name."""
    files = sorted(p for p in folder.iterdir() if p.is_file())
    order = ([p for p in files if p.name == "manifest.json"]
             + [p for p in files if p.suffix == ".json" and p.name != "manifest.json"]
             + [p for p in files if p.suffix == ".md"])
    found = []
    for p in order:
        c = command_in_json(p) if p.suffix == ".json" else command_in_markdown(p)
        if c is not None:
            found.append((p.name, c))
    return found


def git_ignored(paths, root: Path):
    """The subset of ``paths`` git ignores in ``root`` (empty when git or the repository is missing)."""
    paths = [str(p) for p in paths]
    if not paths:
        return set()
    try:
        r = subprocess.run(["git", "-C", str(root), "check-ignore", "--stdin"], input="\n".join(paths),
                           capture_output=True, text=True, timeout=60)
    except (OSError, subprocess.SubprocessError):
        return set()
    if r.returncode not in (0, 1):
        return set()
    return {Path(ln) if Path(ln).is_absolute() else root / ln for ln in r.stdout.splitlines() if ln}


def recorded_wall(obj, depth: int = 0):
    """The wall time a result's JSON records, s: total_wall_s, total_wall_s_with_startup or wall_s
    of a dict, else tune_wall_s (+ probe_wall_s), else the sum over its values; None if none."""
    if depth > 4:
        return None
    if isinstance(obj, dict):
        for k in ("total_wall_s", "total_wall_s_with_startup", "wall_s"):
            if _number(obj.get(k)):
                return float(obj[k])
        if _number(obj.get("tune_wall_s")):
            return float(obj["tune_wall_s"]) + (float(obj["probe_wall_s"]) if _number(obj.get("probe_wall_s")) else 0.0)
        vals = obj.values()
    elif isinstance(obj, list):
        vals = obj
    else:
        return None
    parts = [w for w in (recorded_wall(v, depth + 1) for v in vals if isinstance(v, (dict, list))) if w is not None]
    return sum(parts) if parts else None


def _number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _cost(paths):
    best = None
    for p in paths:
        if p.suffix != ".json":
            continue
        try:
            w = recorded_wall(json.loads(p.read_text()))
        except (OSError, ValueError, UnicodeDecodeError):
            continue
        if w is not None and (best is None or w > best):
            best = w
    return best


def _rel(path: Path, base: Path) -> str:
    return path.relative_to(base).as_posix()


def _resolve(p: str, root: Path) -> Path:
    q = Path(p)
    return (q if q.is_absolute() else root / q).resolve()


def discover(figures: Path, root: Path = REPO) -> Discovery:
    """The results under ``figures`` (a folder under ``root``, where the commands run) and the
    files that belong to none. Pure but for reading files (and one ``git check-ignore``)."""
    figures, root = Path(figures).resolve(), Path(root).resolve()
    all_files = sorted(p for p in figures.rglob("*") if p.is_file())
    ignored = git_ignored(all_files, root)
    all_files = [p for p in all_files if p not in ignored]
    dirs = sorted({figures} | {p.parent for p in all_files} | {a for p in all_files for a in p.parents
                                                               if figures in a.parents})
    raw = []  # (name, kind, command, source, path, via)
    dir_records = {}  # Path -> (name, command)
    subruns = {}
    for d in dirs:
        found = recorded_commands(d) if d.is_dir() else []
        enclosing = next((a for a in d.parents if a in dir_records), None)
        folder_cmd = None
        for fname, cmd in found:
            _, module, args = split_command(cmd)
            src = module_source(module, root)
            flag, _ = output_flag(args, src.read_text() if src else None)
            out = flag_value(args, flag) if flag else None
            via = next((f for f, v in extra_outputs(args).items() if _resolve(v, root) == d
                        and (out is None or _resolve(out, root) != d)), None)
            if via is not None and fname == "manifest.json":  # the files a second output flag wrote here
                raw.append((_rel(d / fname, figures), "file", cmd, _rel(d / fname, figures), d / fname, via))
            elif flag in FILE_FLAGS or d == figures:
                raw.append((_rel(d / fname, figures), "file", cmd, _rel(d / fname, figures), d / fname, None))
            elif folder_cmd is None:
                folder_cmd = (fname, cmd, flag, args)
        if folder_cmd is None:
            continue
        fname, cmd = folder_cmd[:2]
        if enclosing is not None and not (d / "manifest.json").exists():
            subruns[enclosing] = subruns.get(enclosing, 0) + 1
            continue
        dir_records[d] = (_rel(d, figures), cmd)
        raw.append((_rel(d, figures), "dir", cmd, _rel(d / fname, figures), d, None))
    # the files of each result; everything else is unrecorded
    covered = set()
    files_of = {}
    present = set(all_files)
    for name, kind, cmd, source, path, via in raw:
        if kind == "file" and via is not None:  # the manifest and the files it lists
            files_of[name] = tuple(dict.fromkeys([path] + [q for q in (path.parent / f for f in manifest_files(path))
                                                           if q in present]))
        elif kind == "file":
            files_of[name] = (path,)
        else:
            nested = [q for q in dir_records if q != path and path in q.parents]
            files_of[name] = tuple(p for p in all_files if path in p.parents
                                   and not any(q in p.parents for q in nested))
        covered.update(files_of[name])
    records = []
    for name, kind, cmd, source, path, via in raw:
        _, module, args = split_command(cmd)
        src = module_source(module, root)
        flag, default = output_flag(args, src.read_text() if src else None)
        out = flag_value(args, flag) if flag else None
        notes = []
        if src is None:
            notes.append(f"module {module} not found under {root}")
        if flag is None:
            notes.append("the module has no --out or --json flag: its output cannot be redirected")
        if kind == "dir" and out is not None and _resolve(out, root) != path:
            notes.append(f"recorded {flag} {out} is not this folder")
        if kind == "file" and flag in FILE_FLAGS and out is not None and _resolve(out, root) != path:
            notes.append(f"recorded {flag} {out} is not this file")
        same = [n for n, k, c, *_ in raw if c == cmd and n != name]
        if same:
            notes.append("same command as " + ", ".join(same) + ": what makes them differ is not recorded")
        base = path if kind == "dir" else path.parent
        deps = set()
        inputs = redirect(args, flag, "") if flag else list(args)
        for f in extra_outputs(args):
            inputs = redirect(inputs, f, "")
        for tok in inputs:  # the inputs: every path but the outputs
            for part in ([tok] + tok.split("=", 1)[1:]):
                if part.startswith("-") or not part:
                    continue
                q = _resolve(part, root)
                for n2, k2, _, _, p2, _ in raw:
                    if n2 != name and (q == p2 or (k2 == "dir" and p2 in q.parents)):
                        deps.add(n2)
        records.append(Record(name=name, kind=kind, command=cmd, source=source,
                              files=tuple(_rel(p, base) for p in files_of[name]),
                              subruns=subruns.get(path, 0), flag=flag, recorded_out=out, default_out=default,
                              cost_s=_cost(files_of[name]), deps=tuple(sorted(deps)), notes=tuple(notes),
                              via=via))
    records = order_by_dependencies(sorted(records, key=lambda r: r.name))
    return Discovery(tuple(records), tuple(_unrecorded(figures, all_files, covered, raw)))


def _unrecorded(figures, all_files, covered, raw):
    """The files of no result, grouped by the topmost folder holding no result at all."""
    rec_paths = [r[4] for r in raw]

    def holds_result(d):
        return any(p == d or d in p.parents for p in rec_paths)
    groups = {}
    for p in all_files:
        if p in covered:
            continue
        top = p
        for a in p.parents:
            if a == figures or holds_result(a):
                break
            top = a
        key = _rel(top, figures) + ("/" if top.is_dir() else "")
        groups[key] = groups.get(key, 0) + 1
    return [Unrecorded(k, n) for k, n in sorted(groups.items())]


def order_by_dependencies(records):
    """``records`` with every result after those whose files its command reads (stable otherwise)."""
    names = {r.name for r in records}
    done, out, pending = set(), [], list(records)
    while pending:
        for i, r in enumerate(pending):
            if all(d in done or d not in names for d in r.deps):
                break
        else:  # a cycle: keep the order
            i = 0
        r = pending.pop(i)
        done.add(r.name)
        out.append(r)
    return out


def select(records, patterns):
    """The records whose name matches any pattern: a glob (fnmatch) or a substring."""
    if not patterns:
        return list(records)
    return [r for r in records
            if any(fnmatch.fnmatch(r.name, p) or fnmatch.fnmatch(r.name + "/", p) or p in r.name for p in patterns)]


# ---------------------------------------------------------------- comparison


def flatten(obj, prefix: str = ""):
    """{path: leaf} of a JSON value; paths like ``after/robust_cost`` and ``rows[3]/dt``; an empty
    dict or list is a leaf."""
    if isinstance(obj, dict) and obj:
        out = {}
        for k, v in obj.items():
            out.update(flatten(v, f"{prefix}/{k}" if prefix else str(k)))
        return out
    if isinstance(obj, list) and obj:
        out = {}
        for i, v in enumerate(obj):
            out.update(flatten(v, f"{prefix}[{i}]"))
        return out
    return {prefix: obj}


def is_timing(path: str) -> bool:
    """Whether a leaf's path names a wall-clock or compile time (its last key, list indices dropped)."""
    key = re.sub(r"\[\d+\]", "", path).rsplit("/", 1)[-1].lower()
    return any(t in key for t in TIMING_KEYS)


def number_change(old: float, new: float):
    """(absolute, relative) difference; relative is inf when old is 0 and new is not."""
    d = abs(float(new) - float(old))
    if d == 0:
        return 0.0, 0.0
    return d, (d / abs(float(old)) if old != 0 else math.inf)


def diff_json(old, new):
    """(numbers compared, moved numbers, other changed values, missing keys, new keys) between two
    JSON values; moved sorted by largest relative, then absolute, change."""
    a, b = flatten(old), flatten(new)
    moved, changed, compared = [], [], 0
    for path, va in a.items():
        if path not in b:
            continue
        vb = b[path]
        if _number(va) and _number(vb):
            compared += 1
            if va != vb:
                d, r = number_change(va, vb)
                moved.append(Leaf(path, va, vb, d, r, is_timing(path)))
        elif va != vb or type(va) is not type(vb):
            changed.append(Leaf(path, va, vb, None, None, is_timing(path)))
    moved.sort(key=lambda x: (-x.rel_diff, -x.abs_diff, x.path))
    missing = tuple(p for p in a if p not in b)
    new_keys = tuple(p for p in b if p not in a)
    return compared, tuple(moved), tuple(changed), missing, new_keys


def normaliser(module: str, old_args, new_args, scratch: str, recorded_out: str | None, default_out: str | None,
               extra=(), also=()) -> Callable[[str], str]:
    """A function writing the rerun's command line and scratch path in a text back to the recorded
    ones (the command line first, then the bare path; ``extra``: other spellings of the path;
    ``also``: (scratch, recorded) pairs of the second output folders, written back before the path)."""
    pairs = [(" ".join([module, *new_args]), " ".join([module, *old_args]))]
    pairs += sorted(also, key=lambda sr: len(sr[0]), reverse=True)
    back = recorded_out if recorded_out is not None else (default_out or "<default output>")
    pairs += [(s, back) for s in sorted({scratch, *extra}, key=len, reverse=True) if s]

    def norm(text: str) -> str:
        for s, r in pairs:
            if s and s != r:
                text = text.replace(s, r)
        return text
    return norm


def compare_file(old: Path, new: Path, name: str, norm: Callable[[str], str] = lambda s: s,
                 rtol: float = 0.0) -> FileDiff:
    """The difference between a committed file and its rerun (JSON leaf by leaf, others bit for bit).
    A JSON file is "moved" when a number other than a timing changed by more than ``rtol``
    (relative), or any other value or key changed."""
    if not new.is_file():
        return FileDiff(name, "missing", 0, (), (), (), ())
    ob, nb = old.read_bytes(), new.read_bytes()
    if ob == nb:
        return FileDiff(name, "identical", _count_numbers(ob) if old.suffix == ".json" else 0, (), (), (), ())
    try:
        ot, nt = ob.decode(), norm(nb.decode())
    except UnicodeDecodeError:
        return FileDiff(name, "differs", 0, (), (), (), (), note="binary")
    if old.suffix == ".json":
        try:
            oj, nj = json.loads(ot), json.loads(nt)
        except ValueError as e:
            return FileDiff(name, "unreadable", 0, (), (), (), (), note=str(e)[:200])
        compared, moved, changed, missing, new_keys = diff_json(oj, nj)
        beyond = [m for m in moved if not m.timing and m.rel_diff > rtol]
        real = beyond or changed or missing or new_keys
        note = "" if real or not moved else ("only timings moved" if all(m.timing for m in moved)
                                             else f"numbers within rtol {rtol:g}")
        return FileDiff(name, "moved" if real else "identical", compared, moved, changed, missing, new_keys, note=note)
    if ot == nt:
        return FileDiff(name, "identical", 0, (), (), (), (), note="after writing the output path back")
    return FileDiff(name, "differs", 0, (), (), (), (), note="text")


def _count_numbers(data: bytes) -> int:
    try:
        return sum(_number(v) for v in flatten(json.loads(data)).values())
    except ValueError:
        return 0


def record_status(files) -> str:
    """identical when every file is, moved otherwise."""
    return "identical" if all(f.status == "identical" for f in files) else "moved"


# ---------------------------------------------------------------- running


def run_command(argv, cwd: Path, log_stem: Path, env=None, show: bool = False) -> RunResult:
    """Run ``argv`` in ``cwd``, its stdout and stderr to LOG_STEM.stdout/.stderr (and the console
    with ``show``); the exit status, the wall time and the last 3000 characters of stderr. Ctrl-C
    stops the command and propagates."""
    log_stem.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    with open(log_stem.with_suffix(".stdout"), "wb") as fo, open(log_stem.with_suffix(".stderr"), "wb") as fe:
        if show:
            proc = subprocess.Popen(argv, cwd=cwd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
            tees = [threading.Thread(target=_tee, args=(proc.stdout, fo, sys.stdout.buffer), daemon=True),
                    threading.Thread(target=_tee, args=(proc.stderr, fe, sys.stderr.buffer), daemon=True)]
            for t in tees:
                t.start()
        else:
            proc, tees = subprocess.Popen(argv, cwd=cwd, env=env, stdout=fo, stderr=fe), []
        try:
            rc = proc.wait()
        except KeyboardInterrupt:
            _stop(proc)
            raise
        for t in tees:
            t.join()
    err = log_stem.with_suffix(".stderr").read_bytes().decode(errors="replace")
    return RunResult(rc, time.perf_counter() - t0, err[-3000:])


def _tee(src, *dst):
    for chunk in iter(lambda: src.read1(65536), b""):
        for d in dst:
            d.write(chunk)
            d.flush()


def _stop(proc):
    try:
        proc.wait(timeout=10)  # the terminal's Ctrl-C reached it too
    except (subprocess.TimeoutExpired, KeyboardInterrupt):
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def _slug(name: str) -> str:
    return name.replace("/", "--")


def _display(p: Path, root: Path) -> str:
    """``p`` relative to ``root`` where it lies inside, else absolute (the spelling commands get)."""
    p = p.resolve()
    return p.relative_to(root).as_posix() if root in p.parents else str(p)


def regenerate_one(rec: Record, k: int, figures: Path, root: Path, work: Path, *, replace: bool = False,
                   show: bool = False, rtol: float = 0.0, runner=run_command) -> Outcome:
    """Rerun one result into WORK/runs/K-NAME, compare, and (``replace``) copy back."""
    run_dir = work / "runs" / f"{k:02d}-{_slug(rec.name)}"
    target = run_dir if rec.kind == "dir" else run_dir / Path(rec.name).name
    env_add, module, args = split_command(rec.command)
    scratch = _display(target, root)
    base = dict(name=rec.name, command=rec.command, recorded_wall_s=rec.cost_s, scratch=scratch)
    if rec.flag is None:
        return Outcome(run_command="", status="failed", rc=None, wall_s=None, files=(), new_files=(), replaced=(),
                       stderr_tail="not run: " + "; ".join(rec.notes), **base)
    # a folder command recorded by one file (at the top of the figures folder): that file is compared
    passed = run_dir if rec.kind == "dir" or rec.flag in DIR_FLAGS else target
    new_args = redirect(args, rec.flag, _display(passed, root))
    seconds = {f: run_dir / f.lstrip("-") for f in extra_outputs(args)}  # never over the committed files
    for f, p in seconds.items():
        new_args = redirect(new_args, f, _display(p, root))
    argv = [sys.executable, "-m", module, *new_args]
    shown = " ".join(["python", "-m", module, *(shlex.quote(a) for a in new_args)])
    env = dict(os.environ, **env_add) if env_add else None
    (run_dir if rec.kind == "file" else run_dir.parent).mkdir(parents=True, exist_ok=True)
    res = runner(argv, root, work / "runs" / f"{k:02d}-{_slug(rec.name)}.log", env=env, show=show)
    if res.rc != 0:
        return Outcome(run_command=shown, status="failed", rc=res.rc, wall_s=res.wall_s, stderr_tail=res.stderr_tail,
                       files=(), new_files=(), replaced=(), **base)
    old_base = figures / rec.name if rec.kind == "dir" else (figures / rec.name).parent
    new_base = seconds[rec.via] if rec.via in seconds else run_dir
    also = [(s, flag_value(args, f)) for f, p in seconds.items() for s in (_display(p, root), str(p.resolve()))]
    norm = normaliser(module, args, new_args, _display(passed, root), rec.recorded_out, rec.default_out,
                      extra=(str(passed.resolve()),), also=also)
    files = tuple(compare_file(old_base / f, new_base / f, f, norm, rtol) for f in rec.files)
    produced = sorted(_rel(p, new_base) for p in new_base.rglob("*") if p.is_file()) if new_base.is_dir() else []
    new_files = tuple(f for f in produced if f not in set(rec.files))
    replaced = ()
    if replace:
        replaced = tuple(_replace(old_base, new_base, files, norm))
    return Outcome(run_command=shown, status=record_status(files), rc=0, wall_s=res.wall_s,
                   stderr_tail="", files=files, new_files=new_files, replaced=replaced, **base)


def _replace(old_base: Path, new_base: Path, files, norm):
    """Write the rerun's version of every differing committed file over it (text with the recorded
    output path written back); the names written."""
    for f in files:
        if f.status == "identical" and not f.moved:
            continue
        src = new_base / f.file
        if not src.is_file():
            continue
        data = src.read_bytes()
        try:
            data = norm(data.decode())
        except UnicodeDecodeError:
            pass
        write_atomic(old_base / f.file, data)
        yield f.file


# ---------------------------------------------------------------- report


def _fmt(v) -> str:
    if isinstance(v, float):
        return "inf" if math.isinf(v) else f"{v:.6g}"
    s = json.dumps(v) if not isinstance(v, str) else v
    return s if len(s) <= 60 else s[:57] + "..."


def summary_line(outcomes) -> str:
    ran = [o for o in outcomes if o.status in ("identical", "moved", "failed")]
    c = {s: sum(o.status == s for o in outcomes) for s in ("identical", "moved", "failed", "interrupted", "not run")}
    wall = sum(o.wall_s or 0.0 for o in outcomes)
    extra = "".join(f", {s} {c[s]}" for s in ("interrupted", "not run") if c[s])
    return (f"folders rerun {len(ran)}: identical {c['identical']}, moved {c['moved']}, failed {c['failed']}{extra}; "
            f"wall {wall:.0f} s")


def render_markdown(outcomes, unrecorded, meta, top: int = 20) -> str:
    lines = ["# Regenerated results\n", f"Command: `{meta['command']}`\n",
             f"Scratch: `{meta['work']}`; figures: `{meta['figures']}`; started {meta['started']}.\n",
             f"**{summary_line(outcomes)}**\n",
             "| result | status | wall s (recorded) | numbers compared | moved | timings moved | files differing |",
             "|---|---|---|---|---|---|---|"]
    for o in outcomes:
        n = sum(f.compared for f in o.files)
        mv = sum(sum(not m.timing for m in f.moved) for f in o.files)
        tm = sum(sum(m.timing for m in f.moved) for f in o.files)
        fd = sum(f.status in ("differs", "missing", "unreadable") for f in o.files)
        w = "-" if o.wall_s is None else f"{o.wall_s:.0f}"
        rw = "" if o.recorded_wall_s is None else f" ({o.recorded_wall_s:.0f})"
        lines.append(f"| {o.name} | {o.status} | {w}{rw} | {n} | {mv} | {tm} | {fd} |")
    for o in outcomes:
        lines += ["", f"## {o.name}: {o.status}", "", f"Recorded: `{o.command}`  ", f"Ran: `{o.run_command}`"]
        if o.status == "failed":
            lines += ["", f"Exit status {o.rc}; the end of its stderr:", "", "```", o.stderr_tail.rstrip()[-2000:],
                      "```"]
            continue
        if o.status in ("interrupted", "not run"):
            continue
        leaves = sorted(((f.file, m) for f in o.files for m in f.moved if not m.timing),
                        key=lambda x: (-x[1].rel_diff, -x[1].abs_diff))
        if leaves:
            big = leaves[0]
            lines += ["", f"{len(leaves)} numbers moved; largest relative change {_fmt(big[1].rel_diff)} "
                          f"({big[0]}: {big[1].path})" + (f"; the {top} largest:" if len(leaves) > top else ":"), "",
                      "| number | old | new | abs. change | rel. change |", "|---|---|---|---|---|"]
            for fname, m in leaves[:top]:
                lines.append(f"| {fname}: {m.path} | {_fmt(m.old)} | {_fmt(m.new)} | {_fmt(m.abs_diff)} | "
                             f"{_fmt(m.rel_diff)} |")
        timings = [m for f in o.files for m in f.moved if m.timing]
        if timings:
            big = max(timings, key=lambda m: m.rel_diff)
            lines += ["", f"Timings: {len(timings)} moved (largest {big.path}: {_fmt(big.old)} -> {_fmt(big.new)})."]
        for label, get in (("Other values changed", lambda f: [f"{m.path}: {_fmt(m.old)} -> {_fmt(m.new)}"
                                                                for m in f.changed]),
                           ("Keys missing in the rerun", lambda f: list(f.missing_keys)),
                           ("Keys new in the rerun", lambda f: list(f.new_keys))):
            items = [f"{f.file}: {x}" for f in o.files for x in get(f)]
            if items:
                lines += ["", f"{label} ({len(items)}): " + "; ".join(f"`{x}`" for x in items[:8])
                          + ("; ..." if len(items) > 8 else "")]
        other = [f for f in o.files if f.status in ("differs", "missing", "unreadable")]
        same = [f for f in o.files if f.status == "identical" and not f.file.endswith(".json")]
        if other:
            lines += ["", "Files: " + "; ".join(f"`{f.file}` {f.status}" + (f" ({f.note})" if f.note else "")
                                                for f in other)]
        if same:
            lines += ["", f"Non-JSON files identical: {len(same)}."]
        if o.new_files:
            lines += ["", f"New files (not in the committed result): {', '.join(o.new_files[:12])}"
                      + (", ..." if len(o.new_files) > 12 else "")]
        if o.replaced:
            lines += ["", f"Replaced in the figures folder: {', '.join(o.replaced)}"]
    if unrecorded:
        lines += ["", "## No recorded command", "",
                  ", ".join(f"`{u.name}` ({u.files} file{'s' * (u.files != 1)})" for u in unrecorded)]
    return "\n".join(lines) + "\n"


def _leaf_json(m: Leaf):
    return dict(path=m.path, old=m.old, new=m.new, abs=m.abs_diff, rel=m.rel_diff, timing=m.timing)


def report_json(outcomes, unrecorded, meta):
    out = []
    for o in outcomes:
        d = o._asdict()
        d["files"] = [dict(file=f.file, status=f.status, note=f.note, numbers_compared=f.compared,
                           numbers_moved=sum(not m.timing for m in f.moved),
                           timings_moved=sum(m.timing for m in f.moved),
                           moved=[_leaf_json(m) for m in f.moved[:LIST_CAP]],
                           changed=[_leaf_json(m) for m in f.changed[:LIST_CAP]],
                           missing_keys=list(f.missing_keys[:LIST_CAP]), new_keys=list(f.new_keys[:LIST_CAP]))
                      for f in o.files]
        out.append(d)
    return dict(meta, summary=summary_line(outcomes), results=out,
                no_recorded_command=[u._asdict() for u in unrecorded])


def write_report(work: Path, outcomes, unrecorded, meta, top: int) -> None:
    write_json(work / "regenerate.json", report_json(outcomes, unrecorded, meta))
    write_atomic(work / "regenerate.md", render_markdown(outcomes, unrecorded, meta, top))


# ---------------------------------------------------------------- listing


def _duration(s: float) -> str:
    return f"{s:.0f} s" if s < 120 else f"{s / 60:.0f} min"


def _cost_text(r: Record) -> str:
    return "no timing recorded" if r.cost_s is None else f"~{_duration(r.cost_s)} recorded"


def listing(found: Discovery, records) -> str:
    n = len(records)
    lines = []
    for k, r in enumerate(records, 1):
        lines.append(f"{k:>3} / {n}  {r.name}{'/' if r.kind == 'dir' else ''}  [{_cost_text(r)}]")
        lines.append(f"          {r.command}")
        info = [f"recorded in {r.source}"]
        if r.via:
            info.append(f"{len(r.files)} files written through {r.via}")
        if r.subruns:
            info.append(f"{r.subruns} subrun folder{'s' * (r.subruns != 1)} made by this command")
        if r.deps:
            info.append("reads " + ", ".join(r.deps))
        lines.append("          (" + "; ".join(info + list(r.notes)) + ")")
    if found.unrecorded:
        lines.append(f"no recorded command ({len(found.unrecorded)}): "
                     + ", ".join(f"{u.name} ({u.files})" for u in found.unrecorded))
    total = sum(r.cost_s or 0 for r in records)
    lines.append(f"{n} result{'s' * (n != 1)} with a recorded command; recorded wall time {_duration(total)} "
                 f"(for {sum(r.cost_s is not None for r in records)} of them)")
    return "\n".join(lines)


# ---------------------------------------------------------------- command


def build_parser():
    ap = argparse.ArgumentParser(prog="python -m experiments.regenerate", description=__doc__.split("\n\n")[0])
    ap.add_argument("--list", action="store_true",
                    help="print the results found, their commands and recorded wall times; run nothing")
    ap.add_argument("--only", action="append", default=[], metavar="PATTERN",
                    help="rerun only results whose name (relative to --figures) matches this glob or contains this "
                         "text; repeatable (any match)")
    ap.add_argument("--work", type=Path, default=None, metavar="DIR",
                    help="scratch folder for the reruns and the report (must be empty or new; default a new folder "
                         "under results/regenerate/ in --root)")
    ap.add_argument("--replace", action="store_true",
                    help="copy the new files of every result that ran over its committed files")
    ap.add_argument("--figures", type=Path, default=None, metavar="DIR",
                    help="the folder of committed results (default ROOT/docs/figures)")
    ap.add_argument("--root", type=Path, default=REPO, metavar="DIR",
                    help="the folder the commands run in (default: the repository holding this module)")
    ap.add_argument("--top", type=int, default=20, metavar="N",
                    help="moved numbers shown per result in regenerate.md (default 20; regenerate.json keeps up to "
                         "500 per file)")
    ap.add_argument("--rtol", type=float, default=0.0,
                    help="numbers whose relative change is at most this do not make a result moved (they are still "
                         "listed; default 0: any change)")
    ap.add_argument("--show-output", action="store_true",
                    help="also stream each command's stdout and stderr to the console")
    return ap


def main(argv=None, runner=run_command) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    root = args.root.resolve()
    figures = (args.figures if args.figures is not None else root / "docs" / "figures").resolve()
    if not figures.is_dir():
        ap.error(f"--figures: {figures} is not a folder")
    if not args.rtol >= 0:
        ap.error(f"--rtol: must be >= 0, got {args.rtol}")
    if args.top < 0:
        ap.error(f"--top: must be >= 0, got {args.top}")
    found = discover(figures, root)
    records = select(found.records, args.only)
    if args.only and not records:
        ap.error(f"--only: no result matches {args.only}; --list shows them")
    if args.list:
        print(listing(found, records))
        return 0
    if args.work is None:
        (root / "results" / "regenerate").mkdir(parents=True, exist_ok=True)
        work = Path(tempfile.mkdtemp(prefix=time.strftime("%Y%m%d-%H%M%S-"), dir=root / "results" / "regenerate"))
    else:
        work = args.work.resolve()
        if work.exists() and (not work.is_dir() or any(work.iterdir())):
            ap.error(f"--work: {work} exists and is not an empty folder")
        if work == figures or figures in work.parents:
            ap.error(f"--work: {work} lies inside --figures")
        work.mkdir(parents=True, exist_ok=True)
    meta = dict(command=command_line("experiments.regenerate", argv),
                work=str(work), figures=str(figures), root=str(root), started=time.strftime("%Y-%m-%d %H:%M:%S"),
                python=sys.executable, replace=args.replace, rtol=args.rtol)
    outcomes = []
    n = len(records)
    print(f"{n} result{'s' * (n != 1)} to rerun; report in {work / 'regenerate.md'}", flush=True)
    try:
        for k, rec in enumerate(records, 1):
            print(f"[{k} / {n}] {rec.name}: {rec.command}  [{_cost_text(rec)}]", flush=True)
            try:
                o = regenerate_one(rec, k, figures, root, work, replace=args.replace, show=args.show_output,
                                   rtol=args.rtol,
                                   runner=runner)
            except KeyboardInterrupt:
                outcomes.append(Outcome(rec.name, rec.command, "", "interrupted", None, None, rec.cost_s, "", (), (),
                                        (), ""))
                raise
            outcomes.append(o)
            write_report(work, outcomes, found.unrecorded, meta, args.top)
            if o.status == "failed":
                print(f"        failed (exit status {o.rc}): {o.stderr_tail.strip().splitlines()[-1:] or ''}",
                      file=sys.stderr, flush=True)
            else:
                mv = sum(sum(not m.timing for m in f.moved) for f in o.files)
                fd = sum(f.status in ("differs", "missing", "unreadable") for f in o.files)
                print(f"        {o.status} in {o.wall_s:.0f} s: {mv} number{'s' * (mv != 1)} moved, {fd} file"
                      f"{'s' * (fd != 1)} differing"
                      + (f"; replaced {len(o.replaced)} files" if o.replaced else ""), flush=True)
    except KeyboardInterrupt:
        done = {o.name for o in outcomes}
        outcomes += [Outcome(r.name, r.command, "", "not run", None, None, r.cost_s, "", (), (), (), "")
                     for r in records if r.name not in done]
        write_report(work, outcomes, found.unrecorded, meta, args.top)
        print(f"\ninterrupted: the report so far is in {work / 'regenerate.md'}", file=sys.stderr)
        return 130
    write_report(work, outcomes, found.unrecorded, meta, args.top)
    print(summary_line(outcomes) + f"; report in {work / 'regenerate.md'}")
    return 1 if any(o.status == "failed" for o in outcomes) else 0


if __name__ == "__main__":
    sys.exit(main())
