"""Helpers shared by the experiments: atomic file writes, JSON of JAX values, progress."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from scvjax._io import write_atomic  # noqa: F401  (re-exported for the experiments)


def to_jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if hasattr(obj, "_asdict"):
        return to_jsonable(obj._asdict())
    if hasattr(obj, "shape") or isinstance(obj, (np.generic,)):
        a = np.asarray(obj)
        if a.dtype == bool:
            return a.tolist()
        if np.issubdtype(a.dtype, np.integer):
            return a.tolist()
        a = a.astype(float)
        if a.ndim == 0:
            v = float(a)
            return v if np.isfinite(v) else None
        return [to_jsonable(x) for x in a]
    if isinstance(obj, float):
        return obj if np.isfinite(obj) else None
    return obj


def write_json(path: Path, obj) -> None:
    write_atomic(path, json.dumps(to_jsonable(obj), indent=2, allow_nan=False) + "\n")


def save_figure(fig, path: Path, dpi: int = 110) -> None:
    import io
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight")
    write_atomic(path, buf.getvalue())
