"""Hypothesis strategies that build a valid instance of any message kind from its fields."""

from __future__ import annotations

import types
import typing
from typing import Any, Literal

import annotated_types as at
import numpy as np
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from pydantic import BaseModel, ValidationError
from pydantic.fields import FieldInfo

from common.messages import Array, Message

_FLOAT = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False, allow_infinity=False)


def _bounded(field: FieldInfo, base: str) -> st.SearchStrategy[Any]:
    lo = hi = None
    gt = lt = False
    max_len = None
    pattern = None
    for m in field.metadata:
        if isinstance(m, at.Ge):
            lo = m.ge
        elif isinstance(m, at.Gt):
            lo, gt = m.gt, True
        elif isinstance(m, at.Le):
            hi = m.le
        elif isinstance(m, at.Lt):
            hi, lt = m.lt, True
        elif isinstance(m, at.MaxLen):
            max_len = m.max_length
        elif hasattr(m, "pattern") and m.pattern:
            pattern = m.pattern
    if base == "float":
        return st.floats(min_value=lo if lo is not None else -1e6,
                         max_value=hi if hi is not None else 1e6,
                         exclude_min=gt, exclude_max=lt, allow_nan=False, allow_infinity=False)
    if base == "int":
        lo_i = int(lo) + (1 if gt else 0) if lo is not None else -(2**31)
        hi_i = int(hi) - (1 if lt else 0) if hi is not None else 2**31
        return st.integers(min_value=lo_i, max_value=min(hi_i, 2**40))
    if base == "str":
        if pattern:
            return st.from_regex(pattern, fullmatch=True).filter(
                lambda s: max_len is None or len(s) <= max_len)
        return st.text(max_size=min(max_len or 40, 40))
    return st.binary(max_size=min(max_len or 256, 256))


def for_annotation(ann: Any, field: FieldInfo | None = None) -> st.SearchStrategy[Any]:
    origin = typing.get_origin(ann)
    args = typing.get_args(ann)
    if origin is typing.Annotated:
        spec = next((a for a in args[1:] if isinstance(a, Array)), None)
        if spec is not None:
            shape = st.tuples(*[st.just(s) if s is not None else st.integers(0, 8)
                                for s in spec.shape])
            return shape.flatmap(lambda sh: hnp.arrays(spec.dtype, sh))
        return for_annotation(args[0], field)
    if origin in (typing.Union, types.UnionType):
        return st.one_of(*[for_annotation(a, field) for a in args])
    if origin is Literal:
        return st.sampled_from(args)
    if origin is tuple and len(args) == 2 and args[1] is Ellipsis:  # tuple[X, ...]
        return st.lists(for_annotation(args[0]), max_size=8).map(tuple)
    if origin is tuple:
        return st.tuples(*[for_annotation(a) for a in args])
    if origin is list:
        return st.lists(for_annotation(args[0]), max_size=3)
    if origin is dict:
        return st.dictionaries(st.text(max_size=8), for_annotation(args[1]), max_size=3)
    if ann is type(None):
        return st.none()
    if ann is bool:
        return st.booleans()
    if ann is float:
        return _bounded(field, "float") if field else _FLOAT
    if ann is int:
        return _bounded(field, "int") if field else st.integers(-1000, 1000)
    if ann is str:
        return _bounded(field, "str") if field else st.text(max_size=20)
    if ann is bytes:
        return _bounded(field, "bytes") if field else st.binary(max_size=64)
    if isinstance(ann, type) and issubclass(ann, BaseModel):
        return model(ann)
    raise NotImplementedError(f"no strategy for {ann!r}")


def model(cls: type[BaseModel]) -> st.SearchStrategy[Any]:
    fields = {name: for_annotation(f.annotation if not f.metadata else
                                   typing.Annotated[f.annotation, *f.metadata], f)
              for name, f in cls.model_fields.items()}
    return st.fixed_dictionaries(fields).map(lambda d: _valid(cls, d)).filter(lambda m: m is not None)


def _valid(cls: type[BaseModel], data: dict[str, Any]) -> BaseModel | None:
    """The model, or None where a validator across fields refuses the drawn values (a
    victim report's state); each field alone is drawn within its own bounds."""
    try:
        return cls.model_validate(data)
    except ValidationError:
        return None


def message(cls: type[Message]) -> st.SearchStrategy[Message]:
    return model(cls)  # type: ignore[return-value]


def arrays_equal(a: Any, b: Any) -> bool:
    if isinstance(a, np.ndarray):
        return isinstance(b, np.ndarray) and a.dtype == b.dtype and np.array_equal(a, b, equal_nan=True)
    if isinstance(a, BaseModel):
        return type(a) is type(b) and all(arrays_equal(getattr(a, k), getattr(b, k))
                                          for k in type(a).model_fields)
    if isinstance(a, list | tuple):
        return len(a) == len(b) and all(arrays_equal(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(arrays_equal(a[k], b[k]) for k in a)
    return bool(a == b)
