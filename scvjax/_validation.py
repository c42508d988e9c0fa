"""Input validation at the Python boundary (before anything is traced or compiled).

Every check raises ``ValueError`` naming the parameter, the offending value and the
constraint. Checks on *values* are skipped for JAX tracers (the caller is already inside
a transformation such as ``vmap`` or ``grad``, where the values are not known); checks on
shapes always run.
"""
from __future__ import annotations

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


def check_choice(name: str, value: str, choices: Iterable[str]) -> None:
    choices = tuple(choices)
    if value not in choices:
        raise ValueError(f"{name}: unknown option {value!r}; expected one of {choices}")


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
