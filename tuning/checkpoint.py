"""Atomic, checksummed checkpoints of a tuning run (raw parameters + optimiser state + history).

File layout (one ``.npz``): arrays ``leaf_0 .. leaf_{n-1}`` (the flattened pytree) and
``meta``, a JSON string with the step, the history, the run's fingerprint (a hash of every
setting that changes the result) and a SHA-256 of the leaves. Written to a temporary file in
the same folder and renamed, so a crash leaves either the old or the new checkpoint, never a
half-written one. Loading checks the checksum, the fingerprint and the tree structure and
raises ``ValueError`` without touching the file.
"""
from __future__ import annotations

import io
import json
from pathlib import Path

import jax
import numpy as np

from scvjax.outputs import digest_arrays, write_atomic


def _digest(leaves) -> str:
    return digest_arrays(leaves).hexdigest()


def save(path, tree, *, step: int, fingerprint: str, history: list, settings: dict | None = None) -> None:
    """``settings``: the run's settings (JSON), so that a mismatch on resume can name what differs."""
    leaves = [np.asarray(x) for x in jax.tree_util.tree_leaves(tree)]
    meta = dict(step=int(step), fingerprint=fingerprint, history=history, sha256=_digest(leaves),
                n_leaves=len(leaves), settings=settings)
    buf = io.BytesIO()
    np.savez(buf, meta=np.asarray(json.dumps(meta)), **{f"leaf_{i}": a for i, a in enumerate(leaves)})
    write_atomic(path, buf.getvalue())


def _differences(old, new) -> str:
    if not isinstance(old, dict) or not isinstance(new, dict):
        return ""
    keys = sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))
    if not keys:
        return ""
    return "; settings that differ: " + ", ".join(f"{k} (checkpoint {old.get(k)!r}, now {new.get(k)!r})"
                                                  for k in keys[:6])


def load(path, like, *, fingerprint: str, settings: dict | None = None):
    """(tree with the structure of ``like``, step, history) from ``path``; ValueError if unusable."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(str(z["meta"]))
            leaves = [z[f"leaf_{i}"] for i in range(int(meta["n_leaves"]))]
    except (OSError, ValueError, KeyError, json.JSONDecodeError, EOFError) as e:
        raise ValueError(f"checkpoint {path}: unreadable or truncated ({type(e).__name__}: {e})") from None
    except Exception as e:  # zipfile.BadZipFile and friends
        raise ValueError(f"checkpoint {path}: unreadable or truncated ({type(e).__name__}: {e})") from None
    if _digest(leaves) != meta.get("sha256"):
        raise ValueError(f"checkpoint {path}: checksum mismatch (corrupt file)")
    if meta.get("fingerprint") != fingerprint:
        raise ValueError(f"checkpoint {path}: written by a run with different settings (fingerprint "
                         f"{meta.get('fingerprint')!r} != {fingerprint!r}){_differences(meta.get('settings'), settings)}; "
                         "rerun with the checkpoint's settings to resume it, or use another --out for a new run")
    ref_leaves, treedef = jax.tree_util.tree_flatten(like)
    if len(ref_leaves) != len(leaves) or any(np.shape(a) != np.shape(b) for a, b in zip(ref_leaves, leaves)):
        raise ValueError(f"checkpoint {path}: parameter structure does not match this run")
    tree = jax.tree_util.tree_unflatten(treedef, [np.asarray(a, dtype=np.asarray(b).dtype)
                                                  for a, b in zip(leaves, ref_leaves)])
    return tree, int(meta["step"]), list(meta["history"])


def peek_step(path) -> int:
    """The step a checkpoint was written at (0 if it cannot be read: ``load`` then says why)."""
    try:
        with np.load(Path(path), allow_pickle=False) as z:
            return int(json.loads(str(z["meta"]))["step"])
    except Exception:
        return 0


def peek_settings(path) -> dict | None:
    """The settings a checkpoint was written with (None if it cannot be read or has none): a resumed
    run can take the defaults of options added since from them (``python -m tuning --resume``)."""
    try:
        with np.load(Path(path), allow_pickle=False) as z:
            s = json.loads(str(z["meta"])).get("settings")
        return s if isinstance(s, dict) else None
    except Exception:
        return None
