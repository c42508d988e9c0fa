"""Output helpers shared by the CLIs of ``tuning`` and ``experiments``: checked output folders,
JSON of JAX values (NaN/inf -> null), atomic figure writes. No plotting library is imported here:
``save_figure`` takes a finished matplotlib figure."""
from __future__ import annotations

import io
import json
import os
from pathlib import Path

import numpy as np

from scvjax._io import write_atomic  # public here: temporary file + rename

__all__ = ["check_out_dir", "to_jsonable", "write_json", "save_figure", "write_atomic", "digest_arrays"]


def check_out_dir(path, parser=None) -> Path:
    """Refuse an output folder that is a file or cannot be written, before any work starts.

    With an argparse ``parser`` the error goes through ``parser.error`` (exit status 2).
    """
    path = Path(path)
    msg = None
    if path.exists() and not path.is_dir():
        msg = f"--out: {path} exists and is not a folder"
    else:
        probe = path
        while not probe.exists():
            probe = probe.parent
        if not probe.is_dir():
            msg = f"--out: {probe} is not a folder, so {path} cannot be created"
        elif not os.access(probe, os.W_OK | os.X_OK):
            msg = f"--out: {probe} is not writable"
        else:
            try:
                path.mkdir(parents=True, exist_ok=True)
            except OSError as e:
                msg = f"--out: cannot create {path} ({e.strerror})"
    if msg is not None:
        if parser is not None:
            parser.error(msg)
        raise ValueError(msg)
    return path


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
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight")
    write_atomic(path, buf.getvalue())


def digest_arrays(arrays, h=None):
    """SHA-256 (a hashlib object) updated with the dtype, shape and bytes of every array, in order."""
    import hashlib
    h = hashlib.sha256() if h is None else h
    for a in arrays:
        a = np.ascontiguousarray(np.asarray(a))
        h.update(str(a.dtype).encode())
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h
