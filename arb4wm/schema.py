"""Strict, typed reading of what users hand us: experiment specs, notebook parameters, the
testing interface's settings and the command line's numbers.

A schema is a dataclass whose field annotations are the types (``list[int]``, ``float | None``,
``Literal["all", "available"]``, ...). :func:`build` checks a mapping against it without
coercing anything: ``"false"`` is not a bool, ``20.7`` and ``True`` are not integers, a string is
not a list, NaN is not a number. Every error names the source (a file, "a notebook's
parameters"), the key, the bad value and what was expected, and is a :class:`SchemaError` (a
``ValueError``, so the command line prints it as one line).

:func:`read_yaml` reads a YAML mapping and refuses what ``yaml.safe_load`` lets through or turns
into a traceback: duplicate keys (PyYAML keeps the last), anchors and aliases (a few lines of
aliases can stand for more values than memory holds), an empty file, a directory, a binary file,
a parse error (reported with the file's name, line and column). Values shown in an error message
are cut short (:func:`short_repr`)."""
from __future__ import annotations

import dataclasses
import math
import types
import typing
from pathlib import Path
from typing import Any, Literal, Union


class SchemaError(ValueError):
    """A value of the wrong type or outside its range; the message names where it came from."""


def describe(tp) -> str:
    """A type annotation in words: ``list[int] | None`` -> 'a list of integers, or null'."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if tp is Any:
        return "anything"
    if tp is type(None):
        return "null"
    if origin in (Union, types.UnionType):
        return ", or ".join(describe(a) for a in args)
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in args)
    if origin in (list, tuple):
        inner = describe(args[0]) if args else "values"
        return f"a list of {_plural(inner)}"
    if origin is dict or tp is dict:
        return "a mapping"
    return {bool: "true or false", int: "an integer", float: "a number", str: "a string",
            list: "a list"}.get(tp, getattr(tp, "__name__", str(tp)))


def _plural(words: str) -> str:
    for one, many in (("an integer", "integers"), ("a number", "numbers"),
                      ("a string", "strings"), ("true or false", "true/false values"),
                      ("a mapping", "mappings")):
        words = words.replace(one, many)
    return words


def _ok(value, tp) -> bool:
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if tp is Any:
        return True
    if tp is type(None):
        return value is None
    if origin in (Union, types.UnionType):
        return any(_ok(value, a) for a in args)
    if origin is Literal:
        return any(value == a and type(value) is type(a) for a in args)
    if origin in (list, tuple) or tp in (list, tuple):
        if not isinstance(value, (list, tuple)):
            return False
        return not args or all(_ok(v, args[0]) for v in value)
    if origin is dict or tp is dict:
        return isinstance(value, dict)
    if tp is bool:
        return isinstance(value, bool)
    if tp is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if tp is float:
        return (isinstance(value, (int, float)) and not isinstance(value, bool)
                and math.isfinite(value))
    if tp is str:
        return isinstance(value, str)
    return isinstance(value, tp)


def check(value, tp, where: str):
    """``value`` if it is of type ``tp`` (no coercion), else a :class:`SchemaError` naming
    ``where``; a float field accepts an integer and returns it as a float."""
    if not _ok(value, tp):
        raise SchemaError(f"{where}: got {short_repr(value)} ({_kind(value)}), expected "
                          f"{describe(tp)}")
    if tp is float:
        return float(value)
    return value


REPR_LIMIT = 300  # characters of a value an error message shows


def short_repr(value, limit: int = REPR_LIMIT) -> str:
    """``repr(value)`` cut to at most about ``limit`` characters, built without ever writing
    out a large value in full (a list of a million items, a deeply nested one): the first items
    of each list and mapping, the ends of a long string, ``...`` for the rest."""
    import reprlib

    r = reprlib.Repr()
    r.maxlevel, r.maxlist, r.maxtuple, r.maxdict, r.maxset = 4, 12, 12, 12, 12
    r.maxstring = r.maxother = r.maxlong = limit
    text = r.repr(value)
    return text if len(text) <= limit else text[:limit - 3] + "..."


def _kind(value) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true/false"
    if isinstance(value, float) and not math.isfinite(value):
        return "not a finite number"
    return {int: "an integer", float: "a number", str: "a string", list: "a list",
            tuple: "a list", dict: "a mapping"}.get(type(value), type(value).__name__)


def hints(cls) -> dict:
    """``{field: type}`` of a schema dataclass (string annotations resolved)."""
    return typing.get_type_hints(cls)


def build(cls, d, source: str, required: bool = False):
    """An instance of the dataclass ``cls`` from the mapping ``d``, every value type-checked.

    Unknown keys are errors naming the valid ones; ``required`` makes every field mandatory
    (a notebook's parameters cell must define them all), otherwise absent keys take the
    defaults. Value checks beyond types belong to the class (e.g. a ``validate`` method)."""
    if not isinstance(d, dict):
        raise SchemaError(f"{source}: expected a mapping of keys, got {_kind(d)}")
    names = [f.name for f in dataclasses.fields(cls)]
    unknown = [k for k in d if k not in names]
    if unknown:
        raise SchemaError(f"{source}: unknown key(s) {unknown}; valid keys: {', '.join(names)}")
    if required:
        missing = [k for k in names if k not in d]
        if missing:
            raise SchemaError(f"{source}: missing key(s) {missing}")
    types_ = hints(cls)
    values = {k: check(v, types_[k], f"{source}: key {k!r}") for k, v in d.items()}
    return cls(**values)


def check_instance(obj, source: str) -> None:
    """Type-check every field of an existing dataclass instance (one built in Python, where the
    constructor checks nothing)."""
    types_ = hints(type(obj))
    for f in dataclasses.fields(obj):
        check(getattr(obj, f.name), types_[f.name], f"{source}: key {f.name!r}")


# ----------------------------------------------------------------------------- YAML


def _strict_loader():
    import yaml

    class StrictLoader(yaml.SafeLoader):
        """SafeLoader that refuses a key given twice in one mapping."""

    def construct_mapping(loader, node, deep=False):
        seen = {}
        for key_node, _ in node.value:
            key = loader.construct_object(key_node, deep=deep)
            try:
                hash(key)
            except TypeError:
                raise yaml.constructor.ConstructorError(
                    None, None, f"unhashable key {short_repr(key)}", key_node.start_mark) from None
            if key in seen:
                raise yaml.constructor.ConstructorError(
                    None, None, f"key {key!r} is given twice (lines {seen[key] + 1} and "
                    f"{key_node.start_mark.line + 1})", key_node.start_mark)
            seen[key] = key_node.start_mark.line
        return yaml.SafeLoader.construct_mapping(loader, node, deep=deep)

    def compose_node(loader, parent, index):
        # an alias repeats a node: a few lines of aliases of aliases ("billion laughs") stand
        # for more values than memory holds; a spec or overlay writes each value out instead
        event = loader.peek_event()
        if isinstance(event, yaml.AliasEvent) or getattr(event, "anchor", None) is not None:
            name = ("*" if isinstance(event, yaml.AliasEvent) else "&") + str(event.anchor)
            raise yaml.composer.ComposerError(
                None, None, f"YAML anchors and aliases ({name}) are not accepted, expected each "
                f"value written out", event.start_mark)
        return yaml.SafeLoader.compose_node(loader, parent, index)

    StrictLoader.compose_node = compose_node

    StrictLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG,
                                 construct_mapping)
    return StrictLoader


def parse_yaml(text: str, source: str):
    """The YAML document in ``text``; a parse error or duplicate key names ``source``."""
    import yaml

    try:
        return yaml.load(text, Loader=_strict_loader())
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f" (line {mark.line + 1}, column {mark.column + 1})" if mark else ""
        problem = getattr(err, "problem", None) or str(err)
        raise SchemaError(f"{source}: not valid YAML{where}: {problem}") from None


def read_yaml(path, what: str = "spec", allow_empty: bool = False) -> dict:
    """The mapping in the YAML file ``path``; anything else is an error naming the file.
    ``allow_empty``: a file with no keys is an empty mapping (an overlay that changes nothing),
    not an error."""
    path = Path(path)
    if path.is_dir():
        raise SchemaError(f"{path}: is a directory, expected a YAML {what} file")
    if not path.exists():
        raise FileNotFoundError(f"{what} {path} does not exist")
    raw = path.read_bytes()
    if b"\0" in raw:
        raise SchemaError(f"{path}: is a binary file, expected a YAML {what}")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as err:
        raise SchemaError(f"{path}: is not UTF-8 text ({err.reason} at byte {err.start}), "
                          f"expected a YAML {what}") from None
    d = parse_yaml(text, str(path))
    if d is None and allow_empty:
        return {}
    if d is None:
        raise SchemaError(f"{path}: is empty; a {what} names its keys (an empty file would run "
                          f"every default)")
    if not isinstance(d, dict):
        raise SchemaError(f"{path}: expected a mapping of keys, got {_kind(d)}")
    return d


# ----------------------------------------------------------------------------- common checks


def seeds(values, where: str) -> list[int]:
    """Episode seeds: a non-empty list of distinct integers in [0, 2**32 - 1] (what the
    simulators take: :data:`arb4wm.seeds.SEED_MAX`)."""
    from collections import Counter

    from .seeds import SEED_MAX

    values = check(values, list[int], where)
    if not values:
        raise SchemaError(f"{where}: is empty; expected at least one seed")
    bad = [s for s in values if not 0 <= s <= SEED_MAX]
    if bad:
        raise SchemaError(f"{where}: seeds {bad[:5]}{' ...' if len(bad) > 5 else ''} are out of "
                          f"range; seeds are integers in [0, {SEED_MAX}] (2**32 - 1)")
    repeated = sorted(s for s, k in Counter(values).items() if k > 1)
    if repeated:
        raise SchemaError(f"{where}: seed(s) {repeated[:10]} appear more than once; each episode "
                          f"seed names one episode")
    return list(values)


def positive_int(value, where: str, minimum: int = 1) -> int:
    """An integer >= ``minimum`` (booleans and floats refused)."""
    value = check(value, int, where)
    if value < minimum:
        raise SchemaError(f"{where}: got {value}, expected an integer >= {minimum}")
    return value


def number(value, where: str, lo: float | None = None, hi: float | None = None,
           open_lo: bool = False, open_hi: bool = False) -> float:
    """A finite number within [lo, hi] (either end open on request)."""
    value = check(value, float, where)
    bounds = []
    if lo is not None:
        bounds.append(f"{'>' if open_lo else '>='} {lo}")
    if hi is not None:
        bounds.append(f"{'<' if open_hi else '<='} {hi}")
    if ((lo is not None and (value < lo or (open_lo and value == lo)))
            or (hi is not None and (value > hi or (open_hi and value == hi)))):
        raise SchemaError(f"{where}: got {value}, expected a number {' and '.join(bounds)}")
    return value
