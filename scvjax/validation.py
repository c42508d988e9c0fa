"""Input validation at the Python boundary, in one module: every check raises ``ValueError`` naming
the parameter (a dotted path such as ``Scenario.u_max[0]`` or ``TuneConfig.batch``), the offending
value and the constraint. Libraries name parameters; the CLIs translate those names to their
flags in one place each (``experiments._cli``, ``tuning.__main__``).

* values of array inputs (``check_shape``, ``check_finite``, ``check_positive``, ...): checks on
  *values* are skipped for JAX tracers (the caller is already inside a transformation such as
  ``vmap`` or ``grad``, where the values are not known); checks on shapes always run;
* plain Python fields of the static configuration dataclasses (``SimConfig``, ``TuneConfig``,
  ``ObjectiveConfig``, ``Scenario``, ...): ``check_int``, ``check_number``, ``check_numbers``,
  ``check_scalar``, ``check_pair``, ``check_bool``, ``check_option``, ``coerce_scalars``;
* ``from_dict(cls, d, source)``: a dataclass from a JSON object, unknown keys refused with a
  "did you mean".
"""
from __future__ import annotations

import dataclasses
import difflib
import math
from typing import Any, Iterable

import jax
import numpy as np


def is_concrete(x: Any) -> bool:
    """True when ``x`` has a value now (not a tracer inside jit/vmap/grad)."""
    return not isinstance(x, jax.core.Tracer)


def _value(x: Any) -> np.ndarray | None:
    if not is_concrete(x):
        return None
    return np.asarray(x)


def _fmt(v: np.ndarray) -> str:
    if v.size == 1:
        return repr(v.reshape(()).item())
    return np.array2string(v, precision=6, threshold=12)


def check_shape(name: str, x: Any, shape: tuple, *, batched: bool = False) -> None:
    """Exact shape; with ``batched`` also ``(B,) + shape`` (B is checked across leaves elsewhere)."""
    got = tuple(np.shape(x))
    if got == tuple(shape) or (batched and len(got) == len(shape) + 1 and got[1:] == tuple(shape)):
        return
    extra = f" or (B, {', '.join(map(str, shape))})" if batched else ""
    raise ValueError(f"{name}: expected shape {tuple(shape)}{extra}, got {got}")


def first_bad(mask) -> str:
    """' (sample i)' for the first False of a batched boolean mask; '' for a scalar one."""
    m = np.asarray(mask)
    if m.ndim == 0:
        return ""
    return f" (sample {int(np.argmin(m.reshape(m.shape[0], -1).all(axis=1)))})"


def check_finite(name: str, x: Any) -> None:
    v = _value(x)
    if v is None:
        return
    if not np.all(np.isfinite(v)):
        raise ValueError(f"{name}: must be finite, got {_fmt(v)}")


def check_positive(name: str, x: Any, *, allow_inf: bool = False) -> None:
    v = _value(x)
    if v is None:
        return
    if np.any(np.isnan(v)):
        raise ValueError(f"{name}: must be > 0, got NaN in {_fmt(v)}")
    if not allow_inf and not np.all(np.isfinite(v)):
        raise ValueError(f"{name}: must be finite and > 0, got {_fmt(v)}")
    if not np.all(v > 0):
        raise ValueError(f"{name}: must be > 0, got {_fmt(v)}")


def check_nonnegative(name: str, x: Any) -> None:
    v = _value(x)
    if v is None:
        return
    if not np.all(np.isfinite(v)) or not np.all(v >= 0):
        raise ValueError(f"{name}: must be finite and >= 0, got {_fmt(v)}")


def check_interval(name: str, x: Any, lo: float, hi: float, *, closed: str = "[)") -> None:
    v = _value(x)
    if v is None:
        return
    lo_ok = v >= lo if closed[0] == "[" else v > lo
    hi_ok = v <= hi if closed[1] == "]" else v < hi
    if not np.all(np.isfinite(v)) or not np.all(lo_ok & hi_ok):
        raise ValueError(f"{name}: must lie in {closed[0]}{lo}, {hi}{closed[1]}, got {_fmt(v)}")


def check_spd(name: str, x: Any) -> None:
    v = _value(x)
    if v is None:
        return
    if not np.all(np.isfinite(v)):
        raise ValueError(f"{name}: must be finite, got {_fmt(v)}")
    vt = np.swapaxes(v, -1, -2)  # v may be a stack (B, n, n) of matrices
    if not np.allclose(v, vt, rtol=1e-6, atol=1e-12 * max(1.0, float(np.abs(v).max()))):
        raise ValueError(f"{name}: must be symmetric positive definite; it is not symmetric: {_fmt(v)}")
    sym = 0.5 * (v + vt)
    try:  # Cholesky: exact test of positive definiteness, free of the cancellation of eigvalsh
        np.linalg.cholesky(sym)
    except np.linalg.LinAlgError:
        eig = np.linalg.eigvalsh(sym)
        where = first_bad(eig.min(axis=-1) > 0) if sym.ndim == 3 else ""
        raise ValueError(
            f"{name}: must be symmetric positive definite; smallest eigenvalue is {eig.min():.6g}{where}"
        ) from None


def check_dtypes(trees: dict) -> None:
    """Every leaf a real number of a supported precision: float16/bfloat16, complex, strings and
    objects are refused with the leaf's path (tracers are checked by dtype only)."""
    for top, tree in trees.items():
        if tree is None:
            continue
        for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
            name = top + "".join(f".{getattr(k, 'name', getattr(k, 'idx', k))}" for k in path)
            if isinstance(leaf, (str, bytes)):
                raise ValueError(f"{name}: must be a number, got the string {leaf!r}")
            dt = getattr(leaf, "dtype", None)
            if dt is None:
                try:
                    dt = np.asarray(leaf).dtype
                except Exception:  # pragma: no cover - exotic objects
                    raise ValueError(f"{name}: must be a number or an array, got {type(leaf).__name__}") from None
            dt = np.dtype(dt)
            if (dt.kind == "f" and dt.itemsize < 4) or str(dt) == "bfloat16":
                raise ValueError(f"{name}: {dt} is not supported (too coarse for the closed loop); use float32 or "
                                 "float64")
            if dt.kind == "c":
                raise ValueError(f"{name}: must be real, got complex dtype {dt} (use float32 or float64)")
            if dt.kind in "OUSV":
                raise ValueError(f"{name}: must be numeric, got {type(leaf).__name__} of dtype {dt}")


def _is_num(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def coerce_scalars(cfg, fields) -> None:
    """On a frozen dataclass ``cfg``: each of ``fields`` that holds a concrete NumPy / JAX scalar
    (integer or floating) becomes a Python float, so that it is hashable and checked as a number."""
    for f in fields:
        val = getattr(cfg, f)
        if not isinstance(val, (bool, int, float)) and np.ndim(val) == 0 and is_concrete(val):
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
    ok = _is_num(val) and math.isfinite(val) and (val > lo if strict else val >= lo)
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
        _is_num(x) and not math.isnan(x) and (allow_inf or math.isfinite(x)) and (x > lo if strict else x >= lo)
        for x in val)
    if not ok:
        count = f"{n} " if n is not None else ""
        raise ValueError(f"{name}: must be a tuple of {count}{what} {'>' if strict else '>='} {lo:g}"
                         f"{' (inf allowed)' if allow_inf else ''}, got {val!r}")


def check_scalar(name: str, val, *, lo=None, lo_open: bool = False, allow_inf: bool = False) -> None:
    """A plain number (not a bool), finite unless ``allow_inf``, >= ``lo`` (> with ``lo_open``)."""
    if isinstance(val, bool) or not isinstance(val, (int, float)):
        raise ValueError(f"{name}: must be a number, got {val!r}")
    if math.isnan(val) or (not allow_inf and not math.isfinite(val)):
        raise ValueError(f"{name}: must be finite, got {val!r}")
    if lo is not None and (val <= lo if lo_open else val < lo):
        raise ValueError(f"{name}: must be {'>' if lo_open else '>='} {lo}, got {val!r}")


def check_pair(name: str, val, **kw) -> None:
    """A pair (fin, cavitator) of numbers, each checked by ``check_scalar`` with ``kw``."""
    if not (isinstance(val, (tuple, list)) and len(val) == 2):
        raise ValueError(f"{name}: must be a pair (fin, cavitator), got {val!r}")
    for i, x in enumerate(val):
        check_scalar(f"{name}[{i}]", x, **kw)


def from_dict(cls, d, *, source: str):
    """``cls(**d)`` for a dataclass ``cls`` and a JSON object ``d``: a key that is not a field is refused
    naming ``source.key``, with the closest field name; a ValueError of the constructor gets ``source``
    in front of its message."""
    if not isinstance(d, dict):
        raise ValueError(f"{source}: expected a JSON object of {cls.__name__} fields, got {type(d).__name__}")
    names = [f.name for f in dataclasses.fields(cls)]
    for k in d:
        if k not in names:
            close = difflib.get_close_matches(str(k), names, n=1)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            raise ValueError(f"{source}.{k}: unknown field{hint} (expected some of {names})")
    try:
        return cls(**d)
    except ValueError as e:
        raise ValueError(f"{source}: {e}") from None
