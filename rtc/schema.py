"""A small declarative schema: one definition gives validation, defaults and docs.

A schema is a dict of ``key -> Field`` or ``key -> Section``. ``validate``
walks a YAML mapping against it, fills defaults, rejects unknown keys, and
raises :class:`ConfigError` naming the dotted key, the value and what was
expected.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable


class ConfigError(ValueError):
    """A configuration value is wrong; the message names key, value and expectation."""

    def __init__(self, key: str, value: Any, expected: str, source: str | None = None):
        self.key = key
        self.value = value
        self.expected = expected
        where = f"{source}: " if source else ""
        if expected.startswith(UNKNOWN_KEY):   # not the value's fault: say what is wrong
            super().__init__(f"{where}config key '{key}': {expected}")
        else:
            super().__init__(f"{where}config key '{key}': value {value!r}: expected {expected}")


UNKNOWN_KEY = "no such key"
"""The start of ``expected`` for a key the schema does not have."""


_MISSING = object()

MAX_SHAPE_SIDE = 65536
"""The longest axis a frame or actuator grid may have."""
MAX_SHAPE_ELEMENTS = 2 ** 28
"""The most elements a frame or actuator grid may have (1 GiB of float32)."""


@dataclass
class Field:
    """One configuration value.

    Parameters
    ----------
    kind : str
        'str', 'int', 'float', 'bool', 'list', 'any', 'shape', 'choice', 'path',
        'cpus', 'map'.
    default : any
        Default value; omit for a required key.
    doc : str
        One-line description (with units).
    choices : tuple
        Allowed values for 'choice'.
    minimum, maximum : float
        Inclusive numeric bounds.
    nullable : bool
        Whether ``null`` is allowed.
    check : callable
        Extra ``check(value) -> str | None`` returning what was expected on failure.
    """

    kind: str
    default: Any = _MISSING
    doc: str = ""
    choices: tuple = ()
    minimum: float | None = None
    maximum: float | None = None
    nullable: bool = False
    check: Callable | None = None

    @property
    def required(self) -> bool:
        return self.default is _MISSING


@dataclass
class Section:
    """A nested mapping of fields."""

    fields: dict
    doc: str = ""
    optional: bool = False        # the whole section may be absent / null
    open_keys: bool = False       # accept keys not in the schema (driver-specific blocks)
    extra: dict = field(default_factory=dict)


def yaml_number_hint(value) -> str:
    """For a number YAML read as text, how to write it (else ""): YAML 1.1 reads 1e5,
    1.0e5 and 1e-3 as text, it wants a dot and a signed exponent."""
    if not isinstance(value, str):
        return ""
    try:
        float(value)
    except ValueError:
        return ""
    return (f" (YAML reads {value} as text: write it with a dot and a signed exponent, "
            f"e.g. 1.0e+5 or 1.0e-3)")


def _expect_number(key, value, f: Field, integer: bool):
    what = "an integer" if integer else "a number"
    hint = yaml_number_hint(value)
    if hint:
        raise ConfigError(key, value, what + hint)
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(key, value, what)
    if integer and int(value) != value:
        raise ConfigError(key, value, "an integer")
    try:
        finite = math.isfinite(float(value))
    except OverflowError:
        finite = False
    if not finite:
        raise ConfigError(key, value, "a finite number" if not integer else
                          "an integer of a sensible size")
    if f.minimum is not None and value < f.minimum:
        raise ConfigError(key, value, f"a number >= {f.minimum:g}")
    if f.maximum is not None and value > f.maximum:
        raise ConfigError(key, value, f"a number <= {f.maximum:g}")
    return int(value) if integer else float(value)


def check_value(key: str, value, f: Field):
    """Validate one value against its field; return the normalised value."""
    if value is None:
        if f.nullable:
            return None
        raise ConfigError(key, value, f"a {f.kind} value (null is not allowed here)")
    k = f.kind
    if k == "str" or k == "path":
        if not isinstance(value, str) or not value:
            raise ConfigError(key, value, "a non-empty string")
    elif k == "int":
        value = _expect_number(key, value, f, True)
    elif k == "float":
        value = _expect_number(key, value, f, False)
    elif k == "bool":
        if not isinstance(value, bool):
            raise ConfigError(key, value, "true or false")
    elif k == "choice":
        if value not in f.choices:
            raise ConfigError(key, value, "one of " + ", ".join(repr(c) for c in f.choices))
    elif k == "shape":
        if (not isinstance(value, (list, tuple)) or not 1 <= len(value) <= 3
                or any(isinstance(v, bool) or not isinstance(v, int) or v < 1 for v in value)):
            raise ConfigError(key, value, "a list of 1 to 3 positive integers")
        value = [int(v) for v in value]
        if max(value) > MAX_SHAPE_SIDE or math.prod(value) > MAX_SHAPE_ELEMENTS:
            raise ConfigError(key, value, f"at most {MAX_SHAPE_SIDE} along each axis and "
                                          f"{MAX_SHAPE_ELEMENTS} elements in all")
    elif k == "cpus":
        if (not isinstance(value, (list, tuple))
                or any(isinstance(v, bool) or not isinstance(v, int) or v < 0 for v in value)):
            raise ConfigError(key, value, "a list of CPU numbers (integers >= 0)")
        value = [int(v) for v in value]
    elif k == "list":
        if not isinstance(value, (list, tuple)):
            raise ConfigError(key, value, "a list")
        value = list(value)
    elif k == "map":
        if not isinstance(value, dict):
            raise ConfigError(key, value, "a mapping")
    if f.check is not None:
        problem = f.check(value)
        if problem:
            raise ConfigError(key, value, problem)
    return value


def validate(data, schema: Section, prefix: str = "", source: str | None = None) -> dict:
    """Validate mapping ``data`` against ``schema``; return a new dict with defaults."""
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(prefix or "<top level>", data, "a mapping", source)
    out = {}
    known = set(schema.fields)
    for key in data:
        if key not in known and not schema.open_keys:
            where = f"{prefix}.{key}" if prefix else str(key)
            import difflib
            near = difflib.get_close_matches(str(key), sorted(known), n=1, cutoff=0.75)
            hint = f" (did you mean '{near[0]}'?)" if near else ""
            raise ConfigError(where, data[key], f"{UNKNOWN_KEY}{hint}; known keys: "
                              + ", ".join(sorted(known)), source)
    for name, f in schema.fields.items():
        key = f"{prefix}.{name}" if prefix else name
        if isinstance(f, Section):
            sub = data.get(name)
            if sub is None and f.optional:
                out[name] = None
                continue
            out[name] = validate(sub, f, key, source)
            continue
        if name not in data:
            if f.required:
                raise ConfigError(key, None, f"a value: this key is required ({f.doc})", source)
            out[name] = f.default
            continue
        try:
            out[name] = check_value(key, data[name], f)
        except ConfigError as exc:
            raise ConfigError(exc.key, exc.value, exc.expected, source) from None
    if schema.open_keys:
        for key in data:
            if key not in known:
                out[key] = data[key]
    return out


def describe(schema: Section, prefix: str = "") -> list:
    """Lines documenting every key: ``key (kind, default): doc``."""
    lines = []
    for name, f in schema.fields.items():
        key = f"{prefix}.{name}" if prefix else name
        if isinstance(f, Section):
            lines.append(f"{key}: {f.doc}")
            lines.extend(describe(f, key))
        else:
            default = "required" if f.required else f"default {f.default!r}"
            lines.append(f"{key} ({f.kind}, {default}): {f.doc}")
    return lines
