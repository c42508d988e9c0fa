"""Checks of the plain Python fields of the static configuration dataclasses (``SimConfig``,
``TuneConfig``, ``ObjectiveConfig``, ...): each raises ``ValueError`` naming the field and the
constraint. Array-valued inputs (pytrees) are checked by the modules that own them."""
from __future__ import annotations

import math

import numpy as np

from scvjax import validation as v


def _num(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def coerce_scalars(cfg, fields) -> None:
    """On a frozen dataclass ``cfg``: each of ``fields`` that holds a concrete NumPy / JAX scalar
    (integer or floating) becomes a Python float, so that it is hashable and checked as a number."""
    for f in fields:
        val = getattr(cfg, f)
        if not isinstance(val, (bool, int, float)) and np.ndim(val) == 0 and v.is_concrete(val):
            a = np.asarray(val)
            if np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer):
                object.__setattr__(cfg, f, float(a))


def check_int(name: str, val, lo: int = 1) -> None:
    if isinstance(val, bool) or not isinstance(val, int) or val < lo:
        raise ValueError(f"{name}: must be an int >= {lo}, got {val!r}")


def check_number(name: str, val, *, lo: float = 0.0, strict: bool = True, allow_none: bool = False) -> None:
    """A finite number > lo (``strict``) or >= lo."""
    if val is None and allow_none:
        return
    ok = _num(val) and math.isfinite(val) and (val > lo if strict else val >= lo)
    if not ok:
        raise ValueError(f"{name}: must be a finite number {'>' if strict else '>='} {lo:g}, got {val!r}")


def check_bool(name: str, val) -> None:
    if not isinstance(val, bool):
        raise ValueError(f"{name}: must be a bool, got {val!r}")


def check_option(name: str, val, options) -> None:
    if val not in options:
        raise ValueError(f"{name}: unknown option {val!r}; expected one of {tuple(options)}")


def check_numbers(name: str, val, *, n: int | None = None, lo: float = 0.0, strict: bool = True,
                  allow_inf: bool = False, what: str = "numbers") -> None:
    """A tuple of (``n``) numbers > lo (``strict``) or >= lo; inf allowed with ``allow_inf``."""
    ok = isinstance(val, tuple) and len(val) > 0 and (n is None or len(val) == n) and all(
        _num(x) and not math.isnan(x) and (allow_inf or math.isfinite(x)) and (x > lo if strict else x >= lo)
        for x in val)
    if not ok:
        count = f"{n} " if n is not None else ""
        raise ValueError(f"{name}: must be a tuple of {count}{what} {'>' if strict else '>='} {lo:g}"
                         f"{' (inf allowed)' if allow_inf else ''}, got {val!r}")
