"""The configs' bounds are msgspec constraints on their fields (`Annotated[float, Meta(gt=0)]`);
this module checks the same constraints on a struct built in code.

msgspec checks constraints only when it decodes or converts (a scenario file, `--set` overrides:
the error names the field's path, `planner.K: Expected int >= 2`); a struct built in code
(`LinkFault(drop=1.5)`, `msgspec.structs.replace`) would skip them. Every config's `__post_init__`
calls `check_fields(self)`, which reads the constraints from the field annotations, so each bound
is written once, on its field, and `__post_init__` writes out only what spans several fields.
"""

from __future__ import annotations

import math
from functools import cache
from typing import Annotated, Any

import msgspec
from msgspec import inspect as mi

# The bounds most fields share.
Positive = Annotated[float, msgspec.Meta(gt=0.0)]
NonNegative = Annotated[float, msgspec.Meta(ge=0.0)]
Prob = Annotated[float, msgspec.Meta(ge=0.0, le=1.0)]
Share = Annotated[float, msgspec.Meta(gt=0.0, le=1.0)]  # a positive share of a whole
NonNegativeInt = Annotated[int, msgspec.Meta(ge=0)]
PriceFactor = Annotated[float, msgspec.Meta(ge=1.0)]  # a price never cheaper than the base

Bounds = tuple[float | None, float | None, float | None, float | None]  # gt, ge, lt, le


@cache
def _fields(cls: type[msgspec.Struct]) -> tuple[tuple[str, mi.Type], ...]:
    info = mi.type_info(cls)
    assert isinstance(info, mi.StructType)
    return tuple((f.name, f.type) for f in info.fields)


def check_fields(struct: msgspec.Struct) -> None:
    """Raise ValueError naming the first field whose value breaks its declared constraint."""
    for name, kind in _fields(type(struct)):
        problem = _problem(getattr(struct, name), kind)
        if problem is not None:
            raise ValueError(f"{name}{'' if problem.startswith('[') else ' '}{problem}")


def _problem(value: Any, kind: mi.Type) -> str | None:
    """Why `value` breaks the constraints of `kind`, or None. Types are msgspec's to check (they
    are right in code that type-checks); only bounds and lengths are checked here."""
    if isinstance(kind, mi.UnionType):
        problems = [_problem(value, k) for k in kind.types if _has_type(value, k)]
        return None if not problems or None in problems else problems[0]
    if isinstance(kind, (mi.FloatType, mi.IntType)) and isinstance(value, (int, float)):
        return _number_problem(value, (kind.gt, kind.ge, kind.lt, kind.le))
    if isinstance(kind, (mi.ListType, mi.VarTupleType)) and isinstance(value, (list, tuple)):
        if kind.min_length is not None and len(value) < kind.min_length:
            return f"must have at least {kind.min_length} item{'s' * (kind.min_length > 1)}"
        return _items_problem(value, [kind.item_type] * len(value))
    if isinstance(kind, mi.TupleType) and isinstance(value, tuple):
        return _items_problem(value, list(kind.item_types))
    empty_str = isinstance(kind, mi.StrType) and isinstance(value, str) and not value
    if empty_str and kind.min_length:  # type: ignore[union-attr]
        return "must not be empty"
    return None


def _items_problem(values: list[Any] | tuple[Any, ...], kinds: list[mi.Type]) -> str | None:
    for i, (value, kind) in enumerate(zip(values, kinds, strict=False)):
        if (problem := _problem(value, kind)) is not None:
            return f"[{i}] {problem}"
    return None


def _has_type(value: Any, kind: mi.Type) -> bool:
    """Whether `value` is of the union member `kind` (whose bounds then apply)."""
    if isinstance(kind, mi.NoneType):
        return value is None
    if isinstance(kind, mi.LiteralType):
        return value in kind.values
    if isinstance(kind, (mi.FloatType, mi.IntType)):
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    return True


def _number_problem(x: float, bounds: Bounds) -> str | None:
    gt, ge, lt, le = bounds
    low, high = (gt if gt is not None else ge), (lt if lt is not None else le)
    ok = not math.isnan(x)  # NaN is in no range
    ok = ok and (gt is None or x > gt) and (ge is None or x >= ge)
    ok = ok and (lt is None or x < lt) and (le is None or x <= le)
    if ok:
        return None
    if low is not None and high is not None:
        opening, closing = "(" if gt is not None else "[", ")" if lt is not None else "]"
        return f"must be in {opening}{low:g}, {high:g}{closing}"
    if low is not None:
        return f"must be {'>' if gt is not None else '>='} {low:g}"
    return f"must be {'<' if lt is not None else '<='} {high:g}"
