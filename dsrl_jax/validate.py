"""One validator per config field, from the field's annotation.

``check_fields(obj)`` checks every dataclass field of a frozen config against
its declared type before the config's own range checks run: a bool must be a
bool (the string "false" is truthy), an int an int (not 1.5, not 1e999, not a
bool), a float a finite real number, a tuple its length-free elements, ``None``
only where the annotation allows it. Messages name the field.
"""

from __future__ import annotations

import dataclasses
import math
import numbers


def _is_int(v) -> bool:
    return isinstance(v, numbers.Integral) and not isinstance(v, bool)


def _is_real(v) -> bool:
    return isinstance(v, numbers.Real) and not isinstance(v, bool) and math.isfinite(v)


def _split(text: str, sep: str) -> list[str]:
    """``text`` split at ``sep`` outside brackets."""
    parts, depth, start = [], 0, 0
    for i, ch in enumerate(text):
        depth += ch == "["
        depth -= ch == "]"
        if ch == sep and depth == 0:
            parts.append(text[start:i])
            start = i + 1
    return parts + [text[start:]]


def _check(name: str, kind: str, value) -> str | None:
    """Why ``value`` is not of annotation ``kind`` (None when it is)."""
    kind = kind.replace(" ", "")
    options = _split(kind, "|")
    if value is None:
        return None if "None" in options else "must not be None"
    errors = []
    for option in options:
        if option == "None":
            continue
        if option == "bool":
            if isinstance(value, bool):
                return None
            errors.append("must be True or False")
        elif option == "int":
            if _is_int(value):
                return None
            errors.append("must be an integer")
        elif option == "float":
            if _is_real(value):
                return None
            errors.append("must be a finite number")
        elif option == "str":
            if isinstance(value, str):
                return None
            errors.append("must be a string")
        elif option.startswith("tuple["):
            inner = option[len("tuple["):-1]
            if not isinstance(value, tuple):
                errors.append("must be a tuple")
                continue
            parts = _split(inner, ",")
            elem = parts[0] if (len(parts) == 2 and parts[1] == "...") else None
            if elem is None:  # fixed-length tuple[float, float]
                if len(value) != len(parts):
                    errors.append(f"must have {len(parts)} entries")
                    continue
                kinds = parts
            else:
                kinds = [elem] * len(value)
            bad = [_check(name, k, v) for k, v in zip(kinds, value, strict=True)]
            if not any(bad):
                return None
            errors.append("entries " + next(b for b in bad if b))
        else:  # nested tuples and configs: their own checks run
            return None
    return " or ".join(dict.fromkeys(errors)) if errors else None


def check_fields(obj, prefix: str = "") -> None:
    """Raise ValueError naming the first field whose value breaks its type."""
    for f in dataclasses.fields(obj):
        if not f.init or not isinstance(f.type, str):
            continue
        value = getattr(obj, f.name)
        why = _check(f.name, f.type, value)
        if why:
            raise ValueError(f"{prefix}{f.name} {why}, got {value!r}")
