"""The generated parts of docs/services/*.md: tables filled from the code between markers, so they stay true.

Role: a page is hand-written Markdown (role, failure behaviour) with blocks like

    <!-- BEGIN generated: params fusion -->
    ...table written by `dronestab docs`...
    <!-- END generated -->

and `update_page(text)` rewrites every block from its spec. Kinds of block:
- `bus NAME`            what service NAME publishes / subscribes / serves / requests (dronestab/docgen/wiring.py),
                        with each key's message type (schemas/topics.py)
- `cli WORDS`           the options of `dronestab WORDS` (dronestab/cli.py's parser: default and help, units in [])
- `params SECTION`      every tunable of a deployment-file section and its sub-tables (dronestab/config.py `leaves`:
                        default, unit, range, source tag and meaning from the config dataclasses' metadata)
- `fields MODULE:CLASS` the fields of a dataclass without tunable metadata: default and its declaring comment
- `constants MODULE`    a module's upper-case numeric constants with their comments
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import enum
import importlib
import inspect
import io
import re
import textwrap
import tokenize
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, Final

from dronestab.docgen.wiring import ANY, Wiring
from schemas import topics

BLOCK: Final = re.compile(r"(<!-- BEGIN generated: (?P<spec>[^>]*?) -->\n)(?P<body>.*?)(<!-- END generated -->)", re.S)


class DocgenError(ValueError):
    """A generated block names something that does not exist."""


def _cell(value: object) -> str:
    if isinstance(value, enum.Enum):
        value = value.value
    if isinstance(value, float):
        text = f"{value:.6g}"
    elif isinstance(value, str):
        text = f'"{value}"' if value else '""'
    elif isinstance(value, Path):
        text = str(value)
    else:
        text = repr(value)
    if len(text) > 80:
        text = text[:77] + "..."
    return text.replace("|", "\\|").replace("\n", " ")


def _md(s: str) -> str:
    return s.replace("|", "\\|").replace("\n", " ")


def _table(header: tuple[str, ...], rows: list[tuple[str, ...]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines) + "\n"


# --- bus --------------------------------------------------------------------------------------------------------
def bus_block(name: str, wiring: dict[str, Wiring]) -> str:
    if name not in wiring:
        raise DocgenError(f"bus {name}: no such service in dronestab/docgen/wiring.py SERVICES")
    w = wiring[name]
    rows: list[tuple[str, ...]] = []

    def key_rows(direction: str, keys: set[str]) -> None:
        for k in sorted(keys):
            if k == ANY:
                rows.append((direction, "`dronestab/<id>/**`", "every key"))
            else:
                t = topics.TOPICS[k]
                rows.append((direction, f"`{k}`", f"`{t.__name__}` ({t.__module__.replace('.', '/')}.py)"))

    key_rows("in (subscribes)", w.subscribes)
    key_rows("out (publishes)", w.publishes)
    for direction, verbs in (("serves query", w.serves), ("sends query", w.requests)):
        for v in sorted(verbs):
            rows.append((direction, "`ops/<any verb>`" if v == ANY else f"`ops/{v}`", "`OpsRequest` → `OpsReply`"))
    if not rows:
        return "None.\n"
    return _table(("direction", "key (under `dronestab/<id>/`)", "message"), rows)


# --- command line ---------------------------------------------------------------------------------------------
def _subparser(words: list[str]) -> argparse.ArgumentParser:
    from dronestab.cli import build_parser

    parser = build_parser()
    for word in words:
        subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
        if not subs or word not in subs[0].choices:
            raise DocgenError(f"cli {' '.join(words)}: `dronestab` has no command {word!r}")
        parser = subs[0].choices[word]
    return parser


def cli_block(words: list[str]) -> str:
    parser = _subparser(words)
    rows: list[tuple[str, ...]] = []
    for a in parser._actions:
        if isinstance(a, argparse._HelpAction | argparse._SubParsersAction):
            continue
        name = ", ".join(a.option_strings) if a.option_strings else a.dest.upper()
        if a.metavar and a.option_strings and a.nargs != 0:
            name += f" {a.metavar}"
        default = "" if a.default in (None, False, argparse.SUPPRESS) or a.nargs == 0 else _cell(a.default)
        if a.choices is not None and not isinstance(a, argparse._SubParsersAction):
            help_text = f"{a.help or ''} (one of {', '.join(str(c) for c in a.choices)})"
        else:
            help_text = a.help or ""
        rows.append((f"`{name}`", _md(default), _md(help_text)))
    return _table(("option", "default", "meaning"), rows)


# --- tunables of the deployment file --------------------------------------------------------------------------
def params_block(section: str) -> str:
    from dronestab.config import Deployment, leaves

    rows: list[tuple[str, ...]] = []
    for key, value, _hint, spec in leaves(Deployment()):
        if key != section and not key.startswith(section + "."):
            continue
        name = key[len(section) + 1 :]
        if spec is None:
            unit, rng, source, doc = "", "", "", ""
        else:
            unit = "" if spec.unit in ("-", "") or spec.choices is not None else spec.unit
            rng = spec.range_text().rsplit(" (", 1)[0] if spec.choices is None else spec.range_text()
            source, doc = spec.source, spec.doc
        if not doc:
            doc = _field_comments_for(section, name)
        rows.append((f"`{name}`", _cell(value), _md(unit), _md(rng), _md(doc), _md(source)))
    if not rows:
        raise DocgenError(f"params {section}: no such section in dronestab/config.py")
    return _table(("tunable", "default", "unit", "range", "meaning", "source"), rows)


def _field_comments_for(section: str, dotted: str) -> str:
    """The declaring comment of a tunable without metadata (looked up on the dataclass that holds it)."""
    from dronestab.config import Deployment

    obj: Any = Deployment().section(section)
    *path, leaf = dotted.split(".")
    for part in path:
        obj = getattr(obj, part)
    return field_comments(type(obj)).get(leaf, "")


def field_comments(owner: object) -> dict[str, str]:
    """Field (or constant) name → what its declaration says of it, for a class or a module: the string literal that
    follows it (an attribute docstring), else the comment at the end of its last or first line, else the comment
    lines right above it."""
    try:
        source = textwrap.dedent(inspect.getsource(owner))  # type: ignore[arg-type]
    except (OSError, TypeError):
        return {}
    tree = ast.parse(source)
    body = tree.body[0].body if isinstance(owner, type) and isinstance(tree.body[0], ast.ClassDef) else tree.body
    lines = source.splitlines()
    out: dict[str, str] = {}
    for i, node in enumerate(body):
        if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            name = node.target.id
        elif isinstance(node, ast.Assign) and len(node.targets) == 1 and isinstance(node.targets[0], ast.Name):
            name = node.targets[0].id
        else:
            continue
        after = body[i + 1] if i + 1 < len(body) else None
        if isinstance(after, ast.Expr) and isinstance(after.value, ast.Constant) and isinstance(after.value.value, str):
            out[name] = " ".join(after.value.value.split())
            continue
        for lineno in (node.end_lineno, node.lineno):
            comment = _trailing_comment(lines[(lineno or node.lineno) - 1])
            if comment:
                out[name] = comment
                break
        else:
            above = _comment_above(lines, node.lineno - 1)
            if above:
                out[name] = above
    return out


def _comment_above(lines: list[str], index: int) -> str:
    """The comment lines right above line `index` (0-based), joined; section rules (`# ---`) end the search."""
    parts: list[str] = []
    i = index - 1
    while i >= 0 and lines[i].lstrip().startswith("#") and not lines[i].lstrip().startswith("# ---"):
        parts.insert(0, lines[i].lstrip().lstrip("#").strip())
        i -= 1
    return " ".join(parts)


def _trailing_comment(line: str) -> str:
    """The comment at the end of a line of code (not a '#' inside a string), without '# fmt: skip'-style pragmas."""
    try:
        tokens = list(tokenize.generate_tokens(io.StringIO(line).readline))
    except (tokenize.TokenError, IndentationError, SyntaxError):
        return ""
    for tok in tokens:
        if tok.type == tokenize.COMMENT:
            text = tok.string.lstrip("#").strip()
            return "" if text.startswith(("fmt:", "type:", "noqa")) else text
    return ""


def _import(path: str) -> Any:
    module, _, attr = path.partition(":")
    try:
        obj = importlib.import_module(module)
        return getattr(obj, attr) if attr else obj
    except (ImportError, AttributeError) as exc:
        raise DocgenError(f"{path}: {exc}") from exc


def fields_block(path: str) -> str:
    cls = _import(path)
    if not dataclasses.is_dataclass(cls):
        raise DocgenError(f"fields {path}: not a dataclass")
    comments = field_comments(cls)
    rows: list[tuple[str, ...]] = []
    for f in dataclasses.fields(cls):
        if f.default is not dataclasses.MISSING:
            default = _cell(f.default)
        elif f.default_factory is not dataclasses.MISSING:
            default = _cell(f.default_factory())
        else:
            default = "(required)"
        rows.append((f"`{f.name}`", default, _md(comments.get(f.name, ""))))
    return _table(("field", "default", "unit, range and meaning"), rows)


def constants_block(path: str) -> str:
    module = _import(path)
    comments = field_comments(module)
    rows: list[tuple[str, ...]] = []
    for name, value in vars(module).items():
        if name.isupper() and isinstance(value, int | float) and not isinstance(value, bool) and name in comments:
            rows.append((f"`{name}`", _cell(value), _md(comments[name])))
    if not rows:
        raise DocgenError(f"constants {path}: no commented numeric constants")
    return _table(("constant", "value", "unit and meaning"), rows)


# --- pages ----------------------------------------------------------------------------------------------------
def render_block(spec: str, wiring: dict[str, Wiring]) -> str:
    kind, _, arg = spec.strip().partition(" ")
    makers: dict[str, Callable[[], str]] = {
        "bus": lambda: bus_block(arg, wiring),
        "cli": lambda: cli_block(arg.split()),
        "params": lambda: params_block(arg),
        "fields": lambda: fields_block(arg),
        "constants": lambda: constants_block(arg),
    }
    if kind not in makers or not arg:
        raise DocgenError(f"unknown generated block {spec!r}; kinds: {', '.join(makers)}")
    return makers[kind]()


def update_page(text: str, wiring: dict[str, Wiring]) -> str:
    """The page with every generated block rewritten from the code."""
    return BLOCK.sub(lambda m: m.group(1) + render_block(m.group("spec"), wiring) + m.group(4), text)


def block_specs(text: str) -> Iterator[str]:
    for m in BLOCK.finditer(text):
        yield m.group("spec").strip()
