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

__all__ = ["check_out_dir", "check_out_file", "refuse_overwrite", "to_jsonable", "write_json", "save_figure",
           "write_atomic", "digest_arrays"]


def _refuse(msg, parser):
    if parser is not None:
        parser.error(msg)
    raise ValueError(msg)


def _writable_ancestor(path: Path, flag: str):
    """(nearest existing ancestor of ``path``, None) or (None, the one-line reason it cannot be written)."""
    probe = path
    while not probe.exists():
        probe = probe.parent
    if not probe.is_dir():
        return None, f"{flag}: {probe} is not a folder, so {path} cannot be created"
    if not os.access(probe, os.W_OK | os.X_OK):
        return None, f"{flag}: {probe} is not writable"
    return probe, None


def check_out_dir(path, parser=None, *, flag: str = "--out") -> Path:
    """Refuse an output folder that is a file or cannot be written, before any work starts.

    With an argparse ``parser`` the error goes through ``parser.error`` (exit status 2), and the
    folders this call creates are removed again, while still empty, by any later ``parser.error``
    of the same parser: a command that refuses after this check leaves nothing behind.
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        _refuse(f"{flag}: {path} exists and is not a folder", parser)
    _, msg = _writable_ancestor(path, flag)
    if msg is not None:
        _refuse(msg, parser)
    created = []  # deepest first
    p = path
    while not p.exists():
        created.append(p)
        p = p.parent
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        _refuse(f"{flag}: cannot create {path} ({e.strerror})", parser)
    if parser is not None and created:
        _remove_on_refusal(parser, created)
    return path


def _remove_on_refusal(parser, created) -> None:
    """Make ``parser.error`` remove the (still empty) folders in ``created``, deepest first, then refuse."""
    error = parser.error

    def refuse(message):
        for d in created:
            try:
                d.rmdir()
            except OSError:  # not empty (this run wrote into it) or already gone
                break
        error(message)
    parser.error = refuse


def check_out_file(path, parser=None, *, flag: str, overwrite: bool = False) -> Path:
    """Refuse an output file that exists (unless ``overwrite``), is a folder, or whose folder cannot be
    created or written; creates nothing."""
    path = Path(path)
    if path.is_dir():
        _refuse(f"{flag}: {path} is a folder, expected a file", parser)
    if path.exists() and not overwrite:
        _refuse(f"{flag}: {path} exists; pass --overwrite to replace it", parser)
    _, msg = _writable_ancestor(path.parent, flag)
    if msg is not None:
        _refuse(msg, parser)
    return path


def refuse_overwrite(path, parser=None, *, flag: str = "--out", also: str = "") -> None:
    """Refuse when ``path`` (an earlier run's result in the output folder) exists: the caller checks
    its --overwrite (and --resume) before calling. ``also`` names another flag that allows it."""
    path = Path(path)
    if path.exists():
        alt = f" (or {also})" if also else ""
        _refuse(f"{flag}: {path.parent} holds an earlier run ({path.name}); pass --overwrite{alt} to replace it, "
                f"or choose another {flag}", parser)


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
