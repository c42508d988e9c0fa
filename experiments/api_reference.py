"""The API reference, docs/api.md, generated from the docstrings (never written by hand).

    python -m experiments.api_reference            # (re)write docs/api.md
    python -m experiments.api_reference --check    # exit 1, naming the problems, if it is out of date

The public names are every name of ``scvjax.__all__``, grouped by the subpackage that
``scvjax/__init__.py`` imports it from (model, control, sim, study; in ``__all__`` order within
each), then the public names of ``tuning`` by module path (the table of its package docstring: the
package has no ``__all__`` and imports nothing). For each name: its signature
(``inspect.signature``; defaults by ``repr``, or the type name where the repr holds a memory
address), its docstring, for a NamedTuple or dataclass a table of its fields (type, default and
the comment that follows the field in the source), and the public methods and properties the
class defines itself (a controller family's control-law interface, ``INTERFACE``, is described
once in ``scvjax.control.control_law``). A constant (a dict or tuple) and an alias have the
attribute docstring of their definition: the string literal right after the assignment.

``--check`` also fails when a public name has no docstring, when a function (or method) that takes
arguments has no ``Arguments:`` section, or when a field of a NamedTuple / dataclass has no
comment. The output depends on nothing but the source: no memory addresses, no dates.
"""
from __future__ import annotations

import argparse
import ast
import dataclasses
import functools
import importlib
import inspect
import io
import re
import sys
import textwrap
import tokenize
from pathlib import Path
from typing import NamedTuple

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "docs" / "api.md"
GROUPS = ("model", "control", "sim", "study")
# the public surface of tuning is the table in its package docstring (tuning/__init__.py, which has no
# __all__ and imports nothing): "  tuning.module   Name, name, ..." lines, continued on indented lines


def tuning_public() -> tuple:
    """((module, (names...)), ...) from the table of ``tuning.__doc__``, in its order."""
    import tuning
    out, cur = [], None
    for line in (tuning.__doc__ or "").splitlines():
        m = re.match(r"^  (tuning\.\w+)\s+(\S.*)$", line)
        if m:
            cur = [m.group(1), []]
            out.append(cur)
            text = m.group(2)
        elif cur is not None and line.startswith(" " * 10) and line.strip():
            text = line
        else:
            cur = None
            continue
        text = re.sub(r"\([^)]*\)", "", text)
        cur[1] += [n for n in re.findall(r"[A-Za-z_]\w*", text)]
    return tuple((mod, tuple(names)) for mod, names in out)


# the control-law interface every family's config implements (scvjax.control.control_law): documented there
INTERFACE = frozenset({"shapes", "validate", "prepare", "init", "step", "record", "for_training"})
ADDRESS = re.compile(r"0x[0-9a-fA-F]{4,}")
SECTION = re.compile(r"^\s*Arguments:\s*$", re.M)


class Entry(NamedTuple):
    """One public name: where it is documented and what it is."""

    title: str       # the name as a user writes it: 'scvjax.rollout', 'tuning.train.tune'
    group: str       # the heading it is listed under: 'scvjax.model', ..., 'tuning.train'
    name: str        # the bare name
    obj: object      # the object
    module: str      # the module that defines it (for a constant: where it is assigned)


class _Text:
    """An object whose repr is the given text (how a default or an annotation is printed)."""

    def __init__(self, text: str):
        self.text = text

    def __repr__(self) -> str:
        return self.text


# ---- what is public --------------------------------------------------------------------------

@functools.lru_cache(maxsize=None)
def _module_ast(module: str) -> ast.Module:
    return ast.parse(Path(importlib.import_module(module).__file__).read_text())


def _imports(module: str) -> dict:
    """{name: the module it is imported from} for the module's top-level ``from X import name``."""
    out = {}
    for node in _module_ast(module).body:
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            for a in node.names:
                out[a.asname or a.name] = node.module
    return out


def _assignment(module: str, name: str):
    """(module, index of the statement in its body) where ``name`` is assigned at top level, following
    ``from X import name`` chains; None when it is not found."""
    body = _module_ast(module).body
    for i, node in enumerate(body):
        targets = node.targets if isinstance(node, ast.Assign) else [node.target] if isinstance(
            node, ast.AnnAssign) else []
        if any(isinstance(t, ast.Name) and t.id == name for t in targets):
            return module, i
    src = _imports(module).get(name)
    return None if src is None else _assignment(src, name)


def attribute_doc(module: str, name: str):
    """The string literal right after the top-level assignment of ``name`` (PEP 257's attribute
    docstring), None when there is none."""
    found = _assignment(module, name)
    if found is None:
        return None
    mod, i = found
    body = _module_ast(mod).body
    nxt = body[i + 1] if i + 1 < len(body) else None
    if isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant) and isinstance(nxt.value.value, str):
        return inspect.cleandoc(nxt.value.value)
    return None


def entries() -> tuple:
    """(the public names in the order they are documented, problems found while listing them)."""
    import scvjax
    problems, out = [], []
    source = _imports("scvjax")
    by_group = {g: [] for g in GROUPS}
    for name in scvjax.__all__:
        mod = source.get(name, "")
        parts = mod.split(".")
        if len(parts) < 3 or parts[0] != "scvjax" or parts[1] not in GROUPS:
            problems.append(f"scvjax.{name}: not imported in scvjax/__init__.py from one of the subpackages {GROUPS}")
            continue
        obj = getattr(scvjax, name)
        defined = getattr(obj, "__module__", None) if (inspect.isclass(obj) or inspect.isfunction(obj)) else None
        if defined is None:
            found = _assignment(mod, name)
            defined = found[0] if found else mod
        by_group[parts[1]].append(Entry(f"scvjax.{name}", f"scvjax.{parts[1]}", name, obj, defined))
    for g in GROUPS:
        out += by_group[g]
    table = tuning_public()
    if not table:
        problems.append("tuning/__init__.py: its docstring has no table of the public names (tuning.module  Name, ...)")
    for mod, names in table:
        try:
            m = importlib.import_module(mod)
        except ImportError as e:
            problems.append(f"{mod}: listed in tuning's docstring, cannot be imported ({e})")
            continue
        for name in names:
            if not hasattr(m, name):
                problems.append(f"{mod}.{name}: listed in tuning's docstring, not defined there")
                continue
            out.append(Entry(f"{mod}.{name}", mod, name, getattr(m, name), mod))
    return out, problems


# ---- rendering -------------------------------------------------------------------------------

def safe_repr(value) -> str:
    """``repr(value)``, or ``<TypeName>`` when the repr shows a memory address (not reproducible)."""
    text = repr(value)
    return f"<{type(value).__name__}>" if ADDRESS.search(text) else text


def _annotation(a):
    """An annotation as written in the source (a string under ``from __future__ import annotations``)."""
    if a is inspect.Parameter.empty:
        return a
    if not isinstance(a, str):
        return _Text(inspect.formatannotation(a))
    if len(a) >= 2 and a[0] == a[-1] and a[0] in "'\"":  # a quoted forward reference: -> "SimConfig"
        a = a[1:-1]
    return _Text(a)


def signature(obj, name: str, drop_first: bool = False):
    """``name(...)`` with reproducible defaults and annotations as written (``drop_first``: without
    ``self`` / ``cls``); None without a signature."""
    try:
        sig = inspect.signature(obj)
    except (TypeError, ValueError):
        return None
    ann = _annotation
    params = [p.replace(annotation=ann(p.annotation),
                        default=p.default if p.default is inspect.Parameter.empty else _Text(safe_repr(p.default)))
              for p in sig.parameters.values()]
    params = params[1:] if drop_first else params
    sig = sig.replace(parameters=params, return_annotation=ann(sig.return_annotation))
    text = f"{name}{sig}"
    if len(text) <= 100:
        return text
    # one parameter a line: the text of str(sig) split at its top-level commas
    inner, ret = str(sig)[1:].rsplit(")", 1)
    parts, depth, cur = [], 0, ""
    for ch in inner:
        depth += ch in "([{"
        depth -= ch in ")]}"
        if ch == "," and depth == 0:
            parts.append(cur.strip())
            cur = ""
        else:
            cur += ch
    parts.append(cur.strip())
    return f"{name}(\n" + "".join(f"    {p},\n" for p in parts if p) + f"){ret}"


def own_doc(obj):
    """The object's own docstring (a class's auto-generated NamedTuple / dataclass one is none)."""
    doc = obj.__dict__.get("__doc__") if inspect.isclass(obj) else getattr(obj, "__doc__", None)
    if not isinstance(doc, str) or not doc.strip():
        return None
    if inspect.isclass(obj) and doc.startswith(obj.__name__ + "("):
        return None
    return inspect.cleandoc(doc)


def _comments(source: str) -> dict:
    """{line number: (column of '#', column of its text, text)} of every comment in ``source``."""
    out = {}
    for tok in tokenize.generate_tokens(io.StringIO(source).readline):
        if tok.type == tokenize.COMMENT:
            body = tok.string[1:]
            text = body.strip()
            out[tok.start[0]] = (tok.start[1], tok.start[1] + 1 + len(body) - len(body.lstrip()), text)
    return out


def fields(cls) -> list:
    """[(name, annotation, default text or None, description)] of a NamedTuple's or dataclass's fields,
    in order, the description being the field's trailing comment and its continuation lines."""
    try:
        lines, first = inspect.getsourcelines(cls)
    except (OSError, TypeError):
        return []
    source = textwrap.dedent("".join(lines))
    tree = ast.parse(source)
    comments = _comments(source)
    node = tree.body[0]
    if dataclasses.is_dataclass(cls):
        defaults = {}
        for f in dataclasses.fields(cls):
            if f.default is not dataclasses.MISSING:
                defaults[f.name] = safe_repr(f.default)
            elif f.default_factory is not dataclasses.MISSING:
                defaults[f.name] = f"{getattr(f.default_factory, '__name__', 'factory')}()"
        names = [f.name for f in dataclasses.fields(cls)]
    else:
        defaults = {k: safe_repr(v) for k, v in getattr(cls, "_field_defaults", {}).items()}
        names = list(getattr(cls, "_fields", ()))
    out = []
    n_lines = len(source.splitlines())
    for stmt in node.body:
        if not (isinstance(stmt, ast.AnnAssign) and isinstance(stmt.target, ast.Name) and stmt.target.id in names):
            continue
        desc, col = [], None
        c = comments.get(stmt.end_lineno)
        if c is not None:
            desc.append(c[2])
            col, tcol = c[0], c[1]
            ln = stmt.end_lineno + 1
            while ln <= n_lines and ln in comments and not source.splitlines()[ln - 1].split("#", 1)[0].strip():
                hc, tc, text = comments[ln]
                if not (hc >= col or tc >= tcol - 2):
                    break
                desc.append(text)
                ln += 1
        out.append((stmt.target.id, ast.get_source_segment(source, stmt.annotation), defaults.get(stmt.target.id),
                    " ".join(d for d in desc if d)))
    return out


def members(cls) -> list:
    """[(name, function or property, kind)] of the public methods and properties ``cls`` defines itself."""
    out = []
    family = "family" in cls.__dict__
    for name, val in cls.__dict__.items():
        if name.startswith("_") or (family and name in INTERFACE):
            continue
        if isinstance(val, (classmethod, staticmethod)):
            out.append((name, val.__func__, "classmethod" if isinstance(val, classmethod) else "staticmethod"))
        elif isinstance(val, property) and val.fget is not None and val.fget.__name__ != "<lambda>":
            out.append((name, val.fget, "property"))
        elif isinstance(val, functools.cached_property):
            out.append((name, val.func, "property"))
        elif inspect.isfunction(val):
            out.append((name, val, "method"))
    return out


def _takes_arguments(fn, drop_first: bool) -> bool:
    try:
        params = list(inspect.signature(fn).parameters)
    except (TypeError, ValueError):
        return False
    return len(params) > (1 if drop_first else 0)


def _cell(text) -> str:
    return "" if text is None else str(text).replace("|", "\\|").replace("\n", " ")


def _code(text) -> str:
    return "" if text is None else f"`{_cell(text)}`" if "`" not in str(text) else _cell(text)


def _fence(text: str, lang: str) -> list:
    fence = "````" if "```" in text else "```"
    return [f"{fence}{lang}", text, fence, ""]


def kind_of(obj) -> str:
    if inspect.isclass(obj):
        if dataclasses.is_dataclass(obj):
            return "class (frozen dataclass)" if obj.__dataclass_params__.frozen else "class (dataclass)"
        if issubclass(obj, tuple) and hasattr(obj, "_fields"):
            return "class (NamedTuple)"
        return "class"
    if inspect.isfunction(obj):
        return "function"
    return f"constant ({type(obj).__name__})"


def render(entry: Entry, seen: dict, problems: list) -> list:
    """The Markdown of one entry; appends what --check refuses to ``problems``."""
    obj, title = entry.obj, entry.title
    lines = [f"### `{title}`", ""]
    alias = seen.get(id(obj)) if (inspect.isclass(obj) or inspect.isfunction(obj)) else None
    if alias is not None:
        doc = attribute_doc(entry.module if entry.title.startswith("tuning.") else "scvjax", entry.name)
        lines += [f"*alias of `{alias}` (the same object)*", ""]
        if doc is None:
            problems.append(f"{title}: an alias without an attribute docstring (a string right after the assignment)")
        else:
            lines += _fence(doc, "text")
        return lines
    seen[id(obj)] = title
    kind = kind_of(obj)
    lines += [f"*{kind}, defined in `{entry.module}`*", ""]
    if kind.startswith("constant"):
        doc = attribute_doc(entry.module, entry.name)
        value = (f"dict with keys {', '.join(repr(k) for k in obj)}" if isinstance(obj, dict) else safe_repr(obj))
        lines += [f"Value: {_code(value)}", ""]
        if doc is None:
            problems.append(f"{title}: a constant without an attribute docstring (a string right after the assignment)")
        else:
            lines += _fence(doc, "text")
        return lines
    doc = own_doc(obj)
    table = fields(obj) if inspect.isclass(obj) and (dataclasses.is_dataclass(obj) or hasattr(obj, "_fields")) else None
    if not table:
        sig = signature(obj, entry.name)
        if sig is not None:
            lines += _fence(sig, "python")
    if doc is None:
        problems.append(f"{title}: no docstring")
    else:
        lines += _fence(doc, "text")
        if inspect.isfunction(obj) and _takes_arguments(obj, False) and not SECTION.search(doc):
            problems.append(f"{title}: takes arguments but its docstring has no 'Arguments:' section")
        if inspect.isclass(obj) and not table and _takes_arguments(obj, False) and not SECTION.search(doc):
            problems.append(f"{title}: its constructor takes arguments but its docstring has no 'Arguments:' section")
    if table:
        lines += ["| field | type | default | description |", "|---|---|---|---|"]
        for name, ann, default, desc in table:
            if not desc:
                problems.append(f"{title}.{name}: a field without a comment (its description)")
            lines.append(f"| `{name}` | {_code(ann)} | {_code(default)} | {_cell(desc)} |")
        lines.append("")
    if inspect.isclass(obj):
        for name, fn, mkind in members(obj):
            label = f"{entry.name}.{name}"
            lines += [f"#### `{label}`", "", f"*{mkind}*", ""]
            if mkind != "property":
                sig = signature(fn, label, drop_first=mkind != "staticmethod")
                if sig is not None:
                    lines += _fence(sig, "python")
            mdoc = own_doc(fn)
            if mdoc is None:
                problems.append(f"{title}.{name}: no docstring")
                continue
            lines += _fence(mdoc, "text")
            if mkind != "property" and _takes_arguments(fn, mkind != "staticmethod") and not SECTION.search(mdoc):
                problems.append(f"{title}.{name}: takes arguments but its docstring has no 'Arguments:' section")
    return lines


def _anchors(lines) -> dict:
    """{heading text: the anchor GitHub gives it} for the Markdown headings of ``lines`` (a repeated
    heading gets -1, -2, ...: 'scvjax.Rollout' and 'scvjax.rollout' share a slug). Outside code blocks."""
    out, count, fence = {}, {}, None
    for ln in lines:
        m = re.match(r"^(`{3,})", ln)
        if m:
            fence = None if fence == m.group(1) else (fence or m.group(1))
            continue
        if fence is None and re.match(r"^#{1,6} ", ln):
            text = ln.lstrip("#").strip()
            slug = re.sub(r"[^\w\- ]", "", text.lower()).replace(" ", "-")
            n = count.get(slug, 0)
            count[slug] = n + 1
            out.setdefault(text, slug if n == 0 else f"{slug}-{n}")
    return out


def build() -> tuple:
    """(the text of docs/api.md, the problems --check refuses)."""
    items, problems = entries()
    groups = []
    for e in items:
        if not groups or groups[-1][0] != e.group:
            groups.append((e.group, []))
        groups[-1][1].append(e)
    seen, body = {}, []
    for g, es in groups:
        body += [f"## {g}", ""]
        mod = importlib.import_module(g)
        if mod.__doc__:
            body += [inspect.cleandoc(mod.__doc__).split("\n\n")[0].replace("\n", " "), ""]
        for e in es:
            body += render(e, seen, problems)
    lines = ["# API reference", "",
             "Generated from the docstrings by `python -m experiments.api_reference`; do not edit by hand. "
             "`python -m experiments.api_reference --check` (run by `tests/test_api_docs.py`) fails when this file "
             "is out of date, when a public name has no docstring, when a function that takes arguments has no "
             "`Arguments:` section or when a field has no description.", "",
             "Public: every name of `scvjax.__all__` (grouped by the subpackage it comes from; every one is "
             "importable as `scvjax.NAME`), then the public names of `tuning` by module (the table of its package "
             "docstring; import them from their module: "
             "`from tuning.train import TuneConfig, tune`). Notation and units: x = [z m, theta rad, w m/s, "
             "q rad/s], u = [delta_f, delta_c] rad, t in s (`scvjax.model.plant`; docs/model.md). Equation "
             "numbers are the paper's.", "", "## Contents", ""]
    anchors = _anchors(lines + ["## Contents"] + body)
    for g, es in groups:
        lines.append(f"- [{g}](#{anchors[g]}): " + ", ".join(f"[{e.name}](#{anchors[f'`{e.title}`']})" for e in es))
    lines.append("")
    text = "\n".join(lines + body).rstrip("\n") + "\n"
    return text, problems


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments.api_reference", description=__doc__.split("\n\n")[0])
    ap.add_argument("--check", action="store_true", help="write nothing; exit 1 if docs/api.md is out of date or a "
                                                         "public name is undocumented")
    args = ap.parse_args(argv)
    text, problems = build()
    if args.check:
        current = OUT.read_text() if OUT.exists() else None
        if current != text:
            problems.append(f"{OUT.relative_to(ROOT)}: out of date (run python -m experiments.api_reference)")
        for p in problems:
            print(p, file=sys.stderr)
        return 1 if problems else 0
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(text)
    for p in problems:
        print(p, file=sys.stderr)
    print(f"wrote {OUT.relative_to(ROOT)} ({len(text.splitlines())} lines)" +
          (f"; {len(problems)} problem(s) above" if problems else ""))
    return 1 if problems else 0


if __name__ == "__main__":
    raise SystemExit(main())
