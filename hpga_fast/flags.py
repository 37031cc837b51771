"""One flag style for every CLI: dotted keys into a validated dataclass.

Every command line (``train``, ``eval``, ``export``, ``data.generate``, ``profile ...``,
``experiment``) is parsed here against a dataclass whose fields are its flags:

- ``--key=value`` and ``--key value`` are the same (a value may not start with ``--``);
- a bare ``--flag`` (before another flag or at the end) is ``true``, for boolean fields only;
- ``-`` and ``_`` in a key are the same (``--source-demos`` = ``--source_demos``);
- dotted keys reach nested dataclasses (``--train.epochs=30``);
- values are YAML (``--unet.down_dims=[128,256]``, ``--data.path=null``), then coerced and
  checked by the field's type; a string field keeps the text as typed (``--out=2026.json``);
- an unknown key is one line naming it and the closest valid keys (:mod:`difflib`);
- ``--help`` is generated from the fields: key, type, default and a help line each.

The help line of a field is the ``#`` comment on its line and the comment lines right above it
in the dataclass's source (read with :mod:`tokenize` when help is asked for), so the comment
that explains a field in the code is the one users read. This module imports nothing from the
package beyond :mod:`hpga_fast.cli`, so every layer may use it.
"""

from __future__ import annotations

import copy
import dataclasses
import difflib
import functools
import inspect
import io
import textwrap
import tokenize
import types
import typing
from collections.abc import Callable
from typing import Any

import yaml

from hpga_fast.cli import UserError

__all__ = [
    "Parsed",
    "build",
    "coerce",
    "field_help",
    "help_text",
    "leaf_fields",
    "parse",
    "parse_in_out",
    "parse_tree",
]


def _quoted(key: str) -> str:
    return f"'{key}'"


# --------------------------------------------------------------------------- coercion
def coerce(value: Any, tp: Any, key: str, label: Callable[[str], str] = _quoted) -> Any:
    """Convert ``value`` to the annotated type ``tp`` or raise ``ValueError`` quoting it.

    ``label(key)`` is how the key is named in the message (``'train.lr'`` for configs,
    ``--rollouts`` for CLI flags).
    """
    bad = f"invalid value {value!r} for {label(key)}: expected"
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        for a in args:
            if a is type(None):
                continue
            try:
                return coerce(value, a, key, label)
            except ValueError:  # try the next alternative
                pass
        raise ValueError(f"{bad} {_type_name(tp)}")
    if origin is list:
        (inner,) = typing.get_args(tp)
        if not isinstance(value, list | tuple):
            raise ValueError(f"{bad} a list")
        return [coerce(v, inner, f"{key}[{i}]", label) for i, v in enumerate(value)]
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise ValueError(f"{bad} true or false")
    if tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        if isinstance(value, float) and value.is_integer():
            return int(value)
        raise ValueError(f"{bad} an int")
    if tp is float:
        if isinstance(value, int | float) and not isinstance(value, bool):
            return float(value)
        if isinstance(value, str):  # YAML 1.1 reads "1e-4" as a string
            try:
                return float(value)
            except ValueError:
                pass
        raise ValueError(f"{bad} a float")
    if tp is str:
        if isinstance(value, str):
            return value
        raise ValueError(f"{bad} a string")
    if dataclasses.is_dataclass(tp):
        return build(tp, value, key, label=label)
    raise TypeError(f"unsupported config type {tp} for {label(key)}")


def build(
    cls: type, data: Any, prefix: str = "", base: Any = None, label: Callable = _quoted
) -> Any:
    """Overlay mapping ``data`` on a copy of ``base`` (default ``cls()``), a ``cls`` instance.

    Unknown keys raise ``ValueError`` naming the key and the closest valid ones; values go
    through :func:`coerce`. Validation of the whole object is the caller's (``validate()``).
    """
    if not isinstance(data, dict):
        raise ValueError(
            f"invalid value {data!r} for {label(prefix or cls.__name__)}: expected a mapping"
        )
    if hasattr(cls, "upgrade_legacy"):
        data = cls.upgrade_legacy(data)
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    for k in data:
        if k not in names:
            full = f"{prefix}.{k}" if prefix else str(k)
            raise ValueError(f"unknown config key '{full}'{_closest(str(k), names)}")
    obj = copy.deepcopy(base) if base is not None else cls()
    for name, v in data.items():
        full = f"{prefix}.{name}" if prefix else name
        tp = hints[name]
        if dataclasses.is_dataclass(tp):
            setattr(obj, name, build(tp, v, full, getattr(obj, name), label))
        else:
            setattr(obj, name, coerce(v, tp, full, label))
    return obj


def _closest(key: str, valid: list[str]) -> str:
    near = difflib.get_close_matches(key, valid, n=3, cutoff=0.5)
    if near:
        return " (closest: " + ", ".join(near) + ")"
    return f" (valid: {', '.join(sorted(valid))})"


def _type_name(tp: Any) -> str:
    if isinstance(tp, type) and not typing.get_args(tp):
        return tp.__name__
    return str(tp).replace("typing.", "").replace("NoneType", "None")


# --------------------------------------------------------------------------- schema
def leaf_fields(cls: type, prefix: str = "") -> dict[str, Any]:
    """Every settable dotted key of ``cls`` mapped to its type (nested dataclasses expanded)."""
    out: dict[str, Any] = {}
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        key, tp = prefix + f.name, hints[f.name]
        if dataclasses.is_dataclass(tp):
            out |= leaf_fields(tp, key + ".")
        else:
            out[key] = tp
    return out


def _allows(tp: Any, kind: type) -> bool:
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        return kind in typing.get_args(tp)
    return tp is kind


# --------------------------------------------------------------------------- parsing
@dataclasses.dataclass
class Parsed:
    """What :func:`parse_tree` read: the nested flag values, the extra flags, the positionals."""

    tree: dict
    extras: dict[str, Any]
    positional: list[str]
    rest: list[str]  # unknown flags, as --key=value, when passed through


def _set_dotted(tree: dict, dotted: str, value: Any) -> None:
    node = tree
    parts = dotted.split(".")
    for p in parts[:-1]:
        nxt = node.setdefault(p, {})
        if not isinstance(nxt, dict):
            raise UserError(f"unknown flag '{dotted}'")
        node = nxt
    node[parts[-1]] = value


def _value(raw: str, tp: Any, flag: str) -> Any:
    try:
        v = yaml.safe_load(raw)
    except yaml.YAMLError:
        if tp is not None and _allows(tp, str):
            return raw
        raise UserError(f"invalid value {raw!r} for {flag}: not valid YAML") from None
    # A string field keeps what was typed: --out=2026.json, --task=1, --commit=0123abc.
    if tp is not None and _allows(tp, str) and v is not None and not isinstance(v, str):
        return raw
    if v is None and tp is str:  # --ops= on a field that cannot be null: the empty text
        return raw
    return v


def parse_tree(
    argv: list[str],
    cls: type | None,
    *,
    extras: dict[str, Any] | None = None,
    positional: int | None = 0,
    dashes: bool = False,
    passthrough: bool = False,
) -> Parsed:
    """Read ``argv`` in the one flag style (see the module docstring).

    Parameters
    ----------
    argv : the arguments, without the program name.
    cls : the dataclass whose (dotted) fields are the flags; None accepts any key (values
        YAML-parsed, a bare flag is true only where no value follows).
    extras : flags that are not fields, name -> type (``{"preset": str}``); kept apart.
    positional : how many positional arguments may come (None: any number).
    dashes : name keys with ``-`` in messages (``--max-attempts``), else with ``_``.
    passthrough : keep unknown flags in ``rest`` (as ``--key=value``) instead of refusing
        them, for a CLI that hands them on (``profile model`` passes trainer flags).

    Raises
    ------
    UserError
        An unknown key (named, with the closest valid ones), a missing value, a stray argument.
    """
    fields = leaf_fields(cls) if cls is not None else {}
    sections = {k.rsplit(".", 1)[0] for k in fields if "." in k}
    extras = extras or {}
    tree: dict = {}
    got: dict[str, Any] = {}
    pos: list[str] = []
    rest: list[str] = []

    def name(key: str) -> str:
        return "--" + (key.replace("_", "-") if dashes else key)

    i = 0
    while i < len(argv):
        arg = argv[i]
        i += 1
        if not arg.startswith("--") or arg == "--":
            if positional is not None and len(pos) >= positional:
                raise UserError(f"unexpected argument {arg!r}: flags look like --key=value")
            pos.append(arg)
            continue
        key, sep, raw = arg[2:].partition("=")
        key = key.replace("-", "_")
        if not key:
            raise UserError(f"empty flag name in {arg!r}")
        if key in extras:
            tp = extras[key]
        elif cls is None:
            tp = None
        elif key in fields:
            tp = fields[key]
        else:
            hint = " (a section; set one of its keys)" if key in sections else ""
            near = "" if hint else _closest(key, [*fields, *extras])
            near = near.replace("_", "-") if dashes else near
            if passthrough:
                rest.append(arg if sep or not _takes_value(argv, i) else f"{arg}={argv[i]}")
                i += 0 if sep or not _takes_value(argv, i) else 1
                continue
            raise UserError(f"unknown flag '{name(key)[2:]}' in {arg!r}{hint}{near}")
        nxt = argv[i] if i < len(argv) else None
        if sep:
            value = _value(raw, tp, name(key))
        elif tp is not None and _allows(tp, bool):
            # a bare boolean flag is true; "--flag false" also reads as written
            if nxt is not None and isinstance(_yaml_or_none(nxt), bool):
                value = yaml.safe_load(nxt)
                i += 1
            else:
                value = True
        elif nxt is not None and not nxt.startswith("--"):
            value = _value(nxt, tp, name(key))
            i += 1
        elif tp is None:
            value = True
        else:
            raise UserError(f"{name(key)} needs a value ({name(key)}=VALUE or {name(key)} VALUE)")
        if key in extras:
            got[key] = value
        elif tp is not None and typing.get_origin(tp) is list and not isinstance(value, list):
            # a list flag given once per item: --extra=A --extra=B
            _set_dotted(tree, key, [*_get_dotted(tree, key, []), value])
        else:
            _set_dotted(tree, key, value)
    return Parsed(tree, got, pos, rest)


def _takes_value(argv: list[str], i: int) -> bool:
    return i < len(argv) and not argv[i].startswith("--")


def _get_dotted(tree: dict, dotted: str, default: Any) -> Any:
    node: Any = tree
    for p in dotted.split("."):
        if not isinstance(node, dict) or p not in node:
            return default
        node = node[p]
    return node


def _yaml_or_none(raw: str) -> Any:
    try:
        return yaml.safe_load(raw)
    except yaml.YAMLError:
        return None


def parse(
    argv: list[str],
    cls: type,
    *,
    positional: int | None = 0,
    dashes: bool = False,
    passthrough: bool = False,
) -> tuple[Any, Parsed]:
    """Parse ``argv`` into a validated ``cls`` instance; returns it and the :class:`Parsed`
    (positionals, passed-through flags).

    ``cls().validate()`` (when defined) runs after the flags are set; its ``ValueError`` and
    those of :func:`coerce` become :class:`UserError` (one line, exit 2 through ``run_cli``).
    """
    p = parse_tree(argv, cls, positional=positional, dashes=dashes, passthrough=passthrough)

    def label(key: str) -> str:
        return "--" + (key.replace("_", "-") if dashes else key)

    try:
        obj = build(cls, p.tree, label=label)
        if hasattr(obj, "validate"):
            obj.validate()
    except ValueError as e:
        raise UserError(str(e)) from None
    return obj, p


# --------------------------------------------------------------------------- help
@functools.cache
def field_help(cls: type) -> dict[str, str]:
    """Each field's help line: its trailing ``#`` comment and the comment lines above it."""
    try:
        src = textwrap.dedent(inspect.getsource(cls))
    except (OSError, TypeError):  # no source (e.g. a frozen build): keys and defaults only
        return {}
    names = {f.name for f in dataclasses.fields(cls)}
    out: dict[str, str] = {}
    pending: list[str] = []  # comment lines since the last statement (a blank line resets)
    line: list[tokenize.TokenInfo] = []  # tokens of the statement being read
    depth, prev = 0, None
    for tok in tokenize.generate_tokens(io.StringIO(src).readline):
        if tok.type == tokenize.INDENT:
            depth += 1
        elif tok.type == tokenize.DEDENT:
            depth -= 1
        elif tok.type == tokenize.COMMENT:
            pending.append(tok.string.lstrip("#").strip())
        elif tok.type == tokenize.NL:
            if not line and prev is not None and prev.type == tokenize.NL:
                pending = []  # a blank line: the comments above belong to nothing below
        elif tok.type == tokenize.NEWLINE:
            is_field = (
                depth == 1
                and len(line) >= 2
                and line[0].type == tokenize.NAME
                and line[0].string in names
                and line[1].string == ":"
            )
            if is_field and pending:
                out[line[0].string] = " ".join(pending)
            pending, line = [], []
        elif tok.type != tokenize.ENCODING:
            line.append(tok)
        prev = tok
    return out


def _fmt_default(v: Any) -> str:
    if v is dataclasses.MISSING:
        return "required"
    text = yaml.safe_dump(v, default_flow_style=True, width=10**6).strip()
    return text.removesuffix("...").strip()  # a scalar dumps as "true\n..."


def help_text(
    cls: type,
    usage: str,
    *,
    base: Any = None,
    extras: dict[str, tuple[str, str]] | None = None,
    dashes: bool = False,
) -> str:
    """``--help`` for a CLI: ``usage``, then one entry per flag (key, type, default, help).

    ``base`` is the instance whose values are shown as defaults (default ``cls()``); ``extras``
    maps flags that are not fields to ``(type, help)``.
    """
    base = cls() if base is None else base
    rows: list[tuple[str, str, str]] = []
    for k, (tp, hlp) in (extras or {}).items():
        rows.append((k, tp, hlp))

    def walk(c: type, obj: Any, prefix: str) -> None:
        hints = typing.get_type_hints(c)
        helps = field_help(c)
        for f in dataclasses.fields(c):
            tp = hints[f.name]
            if dataclasses.is_dataclass(tp):
                walk(tp, getattr(obj, f.name), prefix + f.name + ".")
                continue
            rows.append(
                (
                    prefix + f.name,
                    f"{_type_name(tp)}, default {_fmt_default(getattr(obj, f.name))}",
                    helps.get(f.name, ""),
                )
            )

    walk(cls, base, "")
    lines = [usage.rstrip("\n"), "", "Flags (--key=value or --key value; - and _ are the same):"]
    for key, tp, hlp in rows:
        shown = key.replace("_", "-") if dashes else key
        lines.append(f"  --{shown}  ({tp})")
        for w in textwrap.wrap(hlp, 92):
            lines.append("      " + w)
    return "\n".join(lines) + "\n"


def parse_in_out(argv: list[str], cls: type, prog: str, doc: str):
    """The ``prog IN OUT [flags]`` form of the data tools: ``(args, in_path, out_path)``, or
    None after printing ``--help``.

    Checked before any work (:class:`UserError`, one line): two files given, OUT writable and
    not IN, and OUT absent unless ``cls`` has ``overwrite`` set.
    """
    import sys
    from pathlib import Path

    from hpga_fast.cli import check_writable_file

    if any(a in ("-h", "--help") for a in argv):
        sys.stdout.write(help_text(cls, f"{prog} IN OUT [flags]\n\n{doc}", dashes=True))
        return None
    args, p = parse(argv, cls, positional=2, dashes=True)
    if len(p.positional) != 2:
        raise UserError(f"give the input and the output file: {prog} IN OUT (see --help)")
    inp, out = (Path(x) for x in p.positional)
    out = check_writable_file(out, "OUT")
    if inp.resolve() == out.resolve():
        raise UserError(f"IN and OUT are the same file {str(inp)!r}")
    if out.exists() and not getattr(args, "overwrite", False):
        raise UserError(f"OUT {str(out)!r} exists; pass --overwrite to replace it")
    return args, inp, out
