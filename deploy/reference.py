"""The generated references: docs/reference/cli.md and docs/reference/configuration.md.

``python -m deploy.reference`` writes both from the code they describe: the command line from
the real ``flock`` parser (:func:`deploy.cli.build_parser`: every command and subcommand with
its help, every option with its value, default and help; internal commands hidden from
``flock --help`` are left out), the configuration from the frozen dataclasses the TOML files
load (every key with its type, default, allowed range from :func:`shared.config.setting`,
unit from its name's suffix, and its doc). ``--check`` writes nothing and exits 1 when a file
is out of date (``tests/test_docs.py`` does the same).

The parser is walked, not printed with ``format_help``: argparse wraps its help to the
terminal's width, and a reference must come out the same on every machine.
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import re
import sys
import types
import typing
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from deploy.cli import build_parser
from deploy.fleet.plan import LINK_KEYS, Fleet
from deploy.run.config import RunConfig
from shared.errors import ConfigError
from shared.model.params import ModelParams
from sim.config import SimConfig

ROOT = Path(__file__).resolve().parents[1]
REGENERATE = "python -m deploy.reference"

# Units of the key names' suffixes (docs: "units in names").
UNITS: tuple[tuple[str, str], ...] = (
    ("_s", "seconds"),
    ("_ms", "milliseconds"),
    ("_tu", "time units a/U"),
    ("_hz", "hertz"),
    ("_m", "metres"),
    ("_mm", "millimetres"),
    ("_px", "pixels"),
    ("_a", "agent radii a"),
    ("_r", "robot radii"),
    ("_deg", "degrees"),
    ("_rad", "radians"),
    ("_m_s", "metres per second"),
    ("_u", "agent speeds U"),
    ("_px_s", "pixels per second"),
    ("_px_s2", "pixels per second squared"),
    ("_deg_s", "degrees per second"),
    ("_rad_per_tu", "radians per time unit"),
    ("_metres_per_px", "metres per pixel"),
    ("_dn", "digital numbers (10-bit sensor counts)"),
    ("_e_per_dn_0db", "electrons per digital number at 0 dB gain"),
    ("_e", "electrons"),
    ("_db", "decibels"),
    ("_v", "volts"),
    ("_v_h", "volts per hour"),
    ("_kb", "kilobytes"),
    ("_mb", "megabytes"),
)


def unit_of(key: str) -> str:
    """The unit a key's name carries (``duration_s`` -> seconds, ``slew_rate_deg_s`` ->
    degrees per second), or ``""``: the longest suffix of :data:`UNITS` that ends it."""
    name = "_" + key
    matches = [(len(suffix), unit) for suffix, unit in UNITS if name.endswith(suffix)]
    return max(matches)[1] if matches else ""


def _cell(text: str) -> str:
    """One Markdown table cell: one line, pipes escaped."""
    return re.sub(r"\s+", " ", text).strip().replace("|", "\\|")


def _prose(text: str) -> str:
    """Docstring text as Markdown: reST literals and roles as code, paragraphs kept."""
    text = re.sub(
        r":[a-z]+:`(~?)([^`]+)`",
        lambda m: "``" + (m.group(2).rsplit(".", 1)[-1] if m.group(1) else m.group(2)) + "``",
        text,
    )
    return text.replace("``", "`")


def slug(heading: str) -> str:
    """GitHub's anchor for a Markdown heading (without the duplicate counter)."""
    text = re.sub(r"[^\w\- ]", "", heading.strip().lower())
    return text.replace(" ", "-")


# --- the command line --------------------------------------------------------------------


def _subcommands(parser: argparse.ArgumentParser) -> list[tuple[str, str, argparse.ArgumentParser]]:
    """``(name, help, parser)`` of each subcommand ``parser --help`` lists, in its order.

    A subcommand registered without a help line, or with ``argparse.SUPPRESS``, is internal
    (started by another command) and left out, as ``--help`` leaves it out."""
    out = []
    for action in parser._actions:
        if not isinstance(action, argparse._SubParsersAction):
            continue
        for choice in action._choices_actions:
            if choice.help is argparse.SUPPRESS:
                continue
            out.append((choice.dest, choice.help or "", action.choices[choice.dest]))
    return out


# What an option's ``type`` converter reads, by the converter's name (others: the name itself).
VALUE_KINDS = {
    "int": "integer",
    "float": "number",
    "_finite": "number",
    "str": "text",
    "Path": "path",
    "_json_list": "JSON list",
    "_point": "X,Y",
}


def _value(action: argparse.Action) -> str:
    """What an option takes: ``flag``, a choice set, or its value's kind."""
    if action.nargs == 0:
        return "flag"
    if action.choices is not None:
        return "one of " + ", ".join(f"`{c}`" for c in action.choices)
    if action.metavar is not None:
        kind = action.metavar if isinstance(action.metavar, str) else " ".join(action.metavar)
    else:
        name = getattr(action.type, "__name__", "str") if action.type is not None else "str"
        kind = VALUE_KINDS.get(name, name.strip("_").replace("_", " "))
    if action.nargs in ("*", "+"):
        kind = f"{kind} ..."
    if isinstance(action, argparse._AppendAction):
        kind += ", repeatable"
    return kind


def _default(action: argparse.Action) -> str:
    if action.required:
        return "required"
    default = action.default
    if default is None or default is argparse.SUPPRESS or action.nargs == 0 or default == []:
        return ""
    if isinstance(default, Path):
        default = str(default)
    return '`""`' if default == "" else f"`{default}`"


def _help(action: argparse.Action, prog: str) -> str:
    text = action.help or ""
    if "%" in text:  # argparse's own expansion (%(default)s, %(choices)s, %%)
        params = {**vars(action), "prog": prog}
        if params.get("choices") is not None:
            params["choices"] = ", ".join(map(str, params["choices"]))
        text = text % params
    return text


def _command_sections(parser: argparse.ArgumentParser, path: str) -> Iterator[str]:
    for name, help_text, sub in _subcommands(parser):
        command = f"{path} {name}"
        lines = [f"## `{command}`", "", _cell(help_text) + ("." if help_text and not help_text.endswith(".") else "")]
        if sub.description:
            lines += ["", _cell(sub.description)]
        children = _subcommands(sub)
        if children:
            lines += [
                "",
                "Subcommands: "
                + ", ".join(f"[`{child}`](#{slug(f'{command} {child}')})" for child, _, _ in children)
                + ".",
            ]
        rows = [
            a
            for a in sub._actions
            if a.help is not argparse.SUPPRESS and not isinstance(a, (argparse._HelpAction, argparse._SubParsersAction))
        ]
        if rows:
            lines += ["", "| argument | value | default | help |", "|---|---|---|---|"]
            for a in rows:
                names = ", ".join(f"`{o}`" for o in a.option_strings) or f"`{a.metavar or a.dest}`"
                lines.append(f"| {names} | {_cell(_value(a))} | {_cell(_default(a))} | {_cell(_help(a, sub.prog))} |")
        yield "\n".join(lines)
        yield from _command_sections(sub, command)


def render_cli(parser: argparse.ArgumentParser | None = None) -> str:
    """docs/reference/cli.md: every public command of ``parser`` (default: ``flock``'s)."""
    parser = parser if parser is not None else build_parser()
    top = _subcommands(parser)
    head = [
        "# Command line reference",
        "",
        (
            f"Generated from the `flock` parser by `{REGENERATE}`: do not edit by hand. "
            "`flock COMMAND --help` prints the same; `flock --version` the installed version. A configuration or input error ends any command "
            "with a one-line `flock: error: ...` and exit status 2."
        ),
        "",
        "| command | what it does |",
        "|---|---|",
    ]
    head += [f"| [`flock {name}`](#{slug(f'flock {name}')}) | {_cell(text)} |" for name, text, _ in top]
    return "\n\n".join(["\n".join(head), *_command_sections(parser, parser.prog)]) + "\n"


# --- the configuration -------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Table:
    """One TOML table to document: its header (``run``, ``[hosts]``), the settings class, the
    instance whose values are its defaults (``None``: the class's field defaults), and the
    keys to show (``None``: all)."""

    name: str
    cls: type
    defaults: Any = None
    keys: tuple[str, ...] | None = None
    array: bool = False


# Keys a file may not set: the loader fills them in (the fleet's ``base`` is the fleet file's
# directory, whatever the file says).
LOADER_KEYS = {(Fleet, "base")}

# Plain tables (``dict`` fields) and the keys they take: the fleet's ``[link]`` sets the worker
# link's fleet-wide settings.
PLAIN_TABLES: dict[tuple[type, str], tuple[str, ...]] = {(Fleet, "link"): LINK_KEYS}


def _hints(cls: type) -> dict[str, Any]:
    try:
        return typing.get_type_hints(cls)
    except NameError:  # a name imported for type checking only
        return {f.name: f.type for f in dataclasses.fields(cls)}


def _field_default(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        try:
            return f.default_factory()
        except ConfigError:  # a placeholder the file must fill in (a fleet's administrator)
            return None
    return None


def _is_instance(value: Any) -> bool:
    return dataclasses.is_dataclass(value) and not isinstance(value, type)


def _array_item(hint: Any) -> type | None:
    """The settings class of ``tuple[Spec, ...]`` (an array of tables), else None."""
    args = typing.get_args(hint)
    if (
        typing.get_origin(hint) is tuple
        and len(args) == 2
        and args[1] is Ellipsis
        and dataclasses.is_dataclass(args[0])
    ):
        return args[0]
    return None


def _nested(cls: type, f: dataclasses.Field, value: Any) -> tuple[type, Any, bool] | None:
    """``(class, defaults, is_array)`` when field ``f`` of ``cls`` is a table, else None."""
    hint = _hints(cls).get(f.name)
    if _is_instance(value):
        return type(value), value, False
    if isinstance(hint, type) and dataclasses.is_dataclass(hint):
        return hint, None, False
    item = _array_item(hint)
    if item is not None:
        return item, None, True
    return None


def tables(name: str, cls: type, defaults: Any = None, array: bool = False) -> Iterator[Table]:
    """The table ``name`` of settings class ``cls`` and every table nested in it, depth first."""
    yield Table(name, cls, defaults, array=array)
    for f in dataclasses.fields(cls):
        if not f.init or (cls, f.name) in LOADER_KEYS:
            continue
        value = getattr(defaults, f.name) if defaults is not None else _field_default(f)
        nested = _nested(cls, f, value)
        child = f"{name}.{f.name}" if name else f.name
        if nested is not None:
            yield from tables(child, *nested)
        elif (cls, f.name) in PLAIN_TABLES:
            link = RunConfig().worker.link
            yield Table(child, type(link), link, keys=PLAIN_TABLES[cls, f.name])


def _type_name(hint: Any, value: Any) -> str:
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if hint is Any:
        return _type_name(type(value), value) if value is not None else "any"
    if origin is typing.Literal:
        return "string"
    if origin in (typing.Union, types.UnionType):
        inner = [a for a in args if a is not type(None)]
        text = " or ".join(_type_name(a, value) for a in inner)
        return f"{text} (optional)" if type(None) in args else text
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return f"list of {_type_name(args[0], None)}"
        return "[" + ", ".join(_type_name(a, None) for a in args) + "]"
    if hint is dict or origin is dict:
        return "table"
    return {bool: "bool", int: "integer", float: "number", str: "string"}.get(
        hint, getattr(hint, "__name__", str(hint))
    )


def toml_value(value: Any) -> str:
    """``value`` as written in a TOML file; ``unset`` for None (leave the key out)."""
    if value is None:
        return "unset"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, float):
        return repr(float(f"{value:.12g}"))  # 0.21, not the 0.21000000000000002 of 6 * 0.035
    if isinstance(value, int):
        return repr(value)
    if isinstance(value, (tuple, list)):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k} = {toml_value(v)}" for k, v in value.items()) + "}"
    return repr(value)


def _bound(value: float) -> str:
    if isinstance(value, int) or (value.is_integer() and abs(value) < 1e12):
        return str(int(value))
    return f"{value:g}"


def _range(meta: typing.Mapping[str, Any]) -> str:
    if meta.get("choices") is not None:
        return "one of " + ", ".join(f"`{toml_value(c)}`" for c in meta["choices"])
    lo, hi = meta.get("lo"), meta.get("hi")
    if lo is not None and hi is not None:
        return f"{'(' if meta.get('lo_open') else '['}{_bound(lo)}, {_bound(hi)}{')' if meta.get('hi_open') else ']'}"
    if lo is not None:
        return f"{'>' if meta.get('lo_open') else '>='} {_bound(lo)}"
    if hi is not None:
        return f"{'<' if meta.get('hi_open') else '<='} {_bound(hi)}"
    return ""


def _paragraphs(cls: type) -> list[str]:
    doc = inspect.getdoc(cls) or ""
    # a dataclass without a docstring gets dataclasses' generated signature: not a doc
    if doc.startswith(cls.__name__ + "("):
        return []
    return [p.strip() for p in re.split(r"\n\s*\n", doc) if p.strip()]


def _bullets(paragraph: str) -> list[str] | None:
    """The items of a paragraph that is a ``- ...`` list, else None."""
    if not paragraph.startswith("- "):
        return None
    return [re.sub(r"\s+", " ", item).strip() for item in re.split(r"(?m)^- ", paragraph) if item.strip()]


# A clause that opens by naming its keys: "``a``, ``b``: what they are".
_NAMED = re.compile(r"^((?:``\w+``(?:, | and | or |/)?)+):\s*")


def key_docs(cls: type) -> dict[str, str]:
    """Each key's doc: ``setting(doc=...)``, else the clause of the class's docstring that
    opens with its name (````key````: ..., or ````a````, ````key````: ...), else ``""``. A
    clause opening with that key alone loses the name (the table says it)."""
    clauses: list[str] = []
    for paragraph in _paragraphs(cls):
        items = _bullets(paragraph)
        for text in items if items is not None else [re.sub(r"\s+", " ", paragraph)]:
            clauses += re.split(r"(?<=;)\s+(?=``)" if items is not None else r"(?<=;)\s+|(?<=\.)\s+(?=[A-Z`(])", text)
    out = {}
    for f in dataclasses.fields(cls):
        doc = f.metadata.get("doc", "")
        if not doc:
            # only a clause that opens with the key: one that merely mentions it is in the
            # prose above the table, and repeating a long sentence on every key it names hides
            # the key's own line
            doc = next((c for c in clauses if (m := _NAMED.match(c)) and f"``{f.name}``" in m.group(1)), "")
            m = _NAMED.match(doc)
            if m and m.group(1) == f"``{f.name}``":
                doc = doc[m.end() :]
        out[f.name] = _prose(doc).rstrip(";").strip()
    return out


def _heading(table: Table) -> str:
    return f"[[{table.name}]]" if table.array else f"[{table.name}]" if table.name else "top-level keys"


def _render_table(table: Table, level: str, seen: dict[type, tuple[str, Any]]) -> str:
    heading = _heading(table)
    lines = [f"{level} `{heading}`" if table.name else f"{level} {heading}", ""]
    fields = [
        f
        for f in dataclasses.fields(table.cls)
        if f.init and (table.cls, f.name) not in LOADER_KEYS and (table.keys is None or f.name in table.keys)
    ]
    defaults = {
        f.name: getattr(table.defaults, f.name) if table.defaults is not None else _field_default(f) for f in fields
    }
    first = seen.get(table.cls)
    if first is not None and table.keys is None:
        anchor, other = first
        changed = [
            f"`{k} = {toml_value(v)}`"
            for k, v in defaults.items()
            if not _nested(table.cls, next(f for f in fields if f.name == k), v)
            and (other is None or getattr(other, k) != v)
        ]
        lines.append(
            f"The keys of [`{anchor}`](#{slug(anchor)})"
            + (f", with these defaults: {', '.join(changed)}." if changed and other is not None else ".")
        )
        return "\n".join(lines)
    if table.keys is None:
        seen[table.cls] = (heading, table.defaults)
    lines += [_prose(p) + "\n" for p in _paragraphs(table.cls) if _bullets(p) is None]
    hints, docs = _hints(table.cls), key_docs(table.cls)
    rows = []
    for f in fields:
        value = defaults[f.name]
        if _nested(table.cls, f, value) is not None or (table.cls, f.name) in PLAIN_TABLES:
            continue
        unit = unit_of(f.name)
        rows.append(
            f"| `{f.name}` | {_cell(_type_name(hints.get(f.name, Any), value))} | `{_cell(toml_value(value))}` "
            f"| {_cell(_range(f.metadata))} | {unit} | {_cell(docs.get(f.name, ''))} |"
        )
    if rows:
        lines += ["| key | type | default | range | unit | doc |", "|---|---|---|---|---|---|", *rows]
    else:
        lines.append("Only tables (below).")
    return "\n".join(lines).rstrip() + "\n"


def _files() -> list[tuple[str, str, list[Table]]]:
    """``(title, what reads it, tables)`` of every TOML file a user writes."""
    return [
        (
            "The run configuration",
            (
                "`flock run --config FILE` and `flock campaign --config FILE` read every table; `flock world "
                "--config` reads `[world]`, `flock worker --config` `[worker]`, `flock sim render --config` "
                "`[render]` and `[admin.palette]`. `[run]` wins over the other tables where they overlap "
                "(robots, clock, frame period, seed, gains); the run folder keeps the resolved file, i.e. "
                "what ran."
            ),
            list(tables("", RunConfig, RunConfig()))[1:],
        ),
        (
            "The administrator's configuration",
            (
                "For vision on a real camera: `flock loop admin FLEET --vision FILE`, the calibrations' and "
                "fleet campaigns' `--vision FILE` and `flock admin detect --config FILE` read the run "
                "configuration's [`[admin]`](#admin) tables (with a fleet, its palette, robot radius and anchor win); `flock admin "
                "palette --config FILE` reads [`[admin.palette]`](#adminpalette)."
            ),
            [],
        ),
        (
            "The fleet file",
            (
                "`flock deploy ... FLEET`, `flock host`, `flock loop admin FLEET`, `flock campaign --fleet`, "
                "`flock calibrate ... --fleet`: the hosts, adapters and robots of a real fleet. `hosts` and "
                "`robots` are arrays of tables (`[[hosts]]`, `[[robots]]`); a relative path is read from the "
                "fleet file's folder."
            ),
            list(tables("", Fleet)),
        ),
        (
            "The simulator",
            (
                "`flock sim ... --set KEY=VALUE` sets a key of `[model]` (repeatable); a simulated run's or "
                "sweep's folder records both tables (`config.toml`, the sweep's spec), which is how a sweep "
                "resumes."
            ),
            [*tables("model", ModelParams, ModelParams()), *tables("sim", SimConfig, SimConfig())],
        ),
    ]


def render_configuration() -> str:
    """docs/reference/configuration.md: every key of every TOML file, from the dataclasses."""
    out = [
        "# Configuration reference",
        "",
        (
            f"Generated from the settings dataclasses by `{REGENERATE}`: do not edit by hand. Every "
            "file is TOML. An unknown table or key, a value of the wrong type or outside its range "
            "is refused before anything starts, naming the full key (`admin.vision.white_dn`) and "
            "the value. A key's unit is in its name:"
        ),
        "",
        "| suffix | unit |",
        "|---|---|",
        *(f"| `{suffix}` | {unit} |" for suffix, unit in UNITS),
        "",
        "Ranges: `[lo, hi]` closed, `(lo, hi)` open. `unset`: the key is left out (TOML has no null).",
    ]
    seen: dict[type, tuple[str, Any]] = {}
    for title, read_by, file_tables in _files():
        out += ["", f"## {title}", "", read_by]
        for table in file_tables:
            out += ["", _render_table(table, "###", seen).rstrip()]
    return "\n".join(out) + "\n"


REFERENCES: dict[str, Callable[[], str]] = {
    "docs/reference/cli.md": render_cli,
    "docs/reference/configuration.md": render_configuration,
}


def stale(root: Path = ROOT) -> list[str]:
    """The references under ``root`` that differ from what the code renders now."""
    out = []
    for rel, render in REFERENCES.items():
        path = root / rel
        if not path.exists() or path.read_text(encoding="utf-8") != render():
            out.append(rel)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog=REGENERATE, description=__doc__.split("\n\n")[0])
    parser.add_argument("--check", action="store_true", help="write nothing; exit 1 if a reference is out of date")
    parser.add_argument("--root", type=Path, default=ROOT, help="the checkout to write into (default: this one)")
    args = parser.parse_args(argv)
    if args.check:
        old = stale(args.root)
        for rel in old:
            print(f"{rel} is out of date: run {REGENERATE}", file=sys.stderr)
        return 1 if old else 0
    for rel, render in REFERENCES.items():
        path = args.root / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(render(), encoding="utf-8")
        print(f"wrote {rel}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
