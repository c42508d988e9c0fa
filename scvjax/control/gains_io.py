"""Gains files: a preset's configuration + parameters (any family) as checked JSON.

Format (``format`` = "scvjax-gains", ``version`` = 2)::

    {"format": "scvjax-gains", "version": 2, "family": "smc" | "lqr" | "pid", "name": "...",
     "base_preset": "recommended", "config": {the family's config fields},
     "params": {the family's parameter fields; "model": {PlantParams}},
     "sha256": hex digest of the canonical JSON of everything else}

Version 1 files (no "family": the sliding-mode controller) are read as before. The
shapes are the family's shape table (``config.shapes``, ``scvjax.control.control_law``).

Fields added after files were first written (the robust adaptive laws' options
``SMCConfig.leakage, dead_zone, projection, freeze_on_saturation`` and parameters
``SMCParams.leak, dead_zone_width, w_max, m_radius, adapt_limit``; any parameter with a
default) are optional: a file without them loads with their defaults, and they are written
only where they differ from those defaults. A preset that uses none of them is therefore
written exactly as before, readable by older versions of this module; one that uses them
round-trips them. The format and version are unchanged.

Loading validates the schema (unknown keys, missing keys, shapes, non-finite numbers,
checksum) and raises ``ValueError`` naming the path of the offending entry. Infinite
actuator limits are stored as the string "inf".
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from scvjax._io import write_atomic
from scvjax.control.control_law import FAMILIES, check_pair
from scvjax.control.smc import ROBUST_OPTIONS
from scvjax.model.plant import PlantParams
from scvjax.control.presets import Preset

FORMAT = "scvjax-gains"
VERSION = 2
_TOP = ("format", "version", "family", "name", "base_preset", "config", "params", "sha256")
_TOP_V1 = tuple(k for k in _TOP if k != "family")
_INF_OK = ("u_max", "rate_max", "w_max", "m_radius", "adapt_limit")
# Configuration fields that a file may omit (their defaults), per family.
_OPTIONAL_CONFIG = {"smc": ROBUST_OPTIONS}


def _enc(a):
    a = np.asarray(a, dtype=float)
    if a.ndim == 0:
        v = float(a)
        return "inf" if v == math.inf else v
    return [_enc(x) for x in a]


def _canonical(d) -> str:
    return json.dumps(d, sort_keys=True, separators=(",", ":"), allow_nan=True)


def _is_default(value, default) -> bool:
    a, b = np.asarray(value, dtype=float), np.asarray(default, dtype=float)
    return a.shape == b.shape and bool(np.array_equal(a, b))


def gains_to_dict(preset: Preset, base_preset: str | None = None) -> dict:
    check_pair(preset.config, preset.params, "preset.params")
    optional = preset.params._field_defaults
    params = {f: _enc(getattr(preset.params, f)) for f in preset.params._fields
              if f != "model" and not (f in optional and _is_default(getattr(preset.params, f), optional[f]))}
    params["model"] = {f: float(getattr(preset.params.model, f)) for f in PlantParams._fields}
    config = dataclasses.asdict(preset.config)
    for f in _OPTIONAL_CONFIG.get(preset.config.family, ()):
        if config[f] == type(preset.config).__dataclass_fields__[f].default:
            del config[f]
    body = {"format": FORMAT, "version": VERSION, "family": preset.config.family, "name": preset.name,
            "base_preset": base_preset or preset.name, "config": config, "params": params}
    body["sha256"] = hashlib.sha256(_canonical(body).encode()).hexdigest()
    return body


def save_gains(path, preset: Preset, *, base_preset: str | None = None) -> None:
    """Write ``preset`` atomically (temporary file + rename) to ``path``.

    The format of the module docstring (version 2, any family, with a checksum); the parent folders
    are created. Stored: the family, name, base_preset, config fields and parameter fields (the
    robust laws' ones only where they differ from their defaults); not the description.

    Arguments:
      path: the file to write (str or Path), e.g. ``gains.json``.
      preset: a ``Preset`` (``get_preset``, ``load_gains``, a tuned result).
      base_preset: the preset it was derived from, recorded as "base_preset"; default ``preset.name``.

    Raises:
      ValueError: ``preset.params`` not of ``preset.config``'s family, or a NaN / -inf value (not
        representable in the file).
    """
    d = gains_to_dict(preset, base_preset)
    write_atomic(path, json.dumps(d, indent=2, allow_nan=False) + "\n")


def _dec(path: str, value, shape, allow_inf: bool):
    if isinstance(value, str):
        if allow_inf and value == "inf":
            return math.inf
        raise ValueError(f"{path}: expected a number, got {value!r}")
    a = np.asarray(value, dtype=object)
    if a.shape != tuple(shape):
        raise ValueError(f"{path}: expected shape {tuple(shape)}, got {a.shape}")
    flat = []
    for i, x in enumerate(a.reshape(-1)):
        if allow_inf and x == "inf":
            flat.append(math.inf)
            continue
        if isinstance(x, bool) or not isinstance(x, (int, float)):
            raise ValueError(f"{path}[{i}]: expected a number, got {x!r}")
        if not math.isfinite(x):
            raise ValueError(f"{path}[{i}]: must be finite, got {x!r}")
        flat.append(float(x))
    return np.asarray(flat, dtype=float).reshape(shape)


def _check_keys(obj, allowed, path: str, optional=()) -> None:
    """obj must be a JSON object with the keys ``allowed``, each present unless in ``optional``."""
    if not isinstance(obj, dict):
        raise ValueError(f"{path}: expected a JSON object, got {type(obj).__name__}")
    for k in obj:
        if k not in allowed:
            raise ValueError(f"{path}.{k}: unknown key (expected {tuple(allowed)})")
    for k in allowed:
        if k not in obj and k not in optional:
            raise ValueError(f"{path}.{k}: missing key")


def gains_from_dict(d: dict, *, source: str = "gains") -> Preset:
    if not isinstance(d, dict):
        raise ValueError(f"{source}: expected a JSON object, got {type(d).__name__}")
    version = d.get("version")
    if version not in (1, VERSION):
        raise ValueError(f"{source}.version: expected 1 or {VERSION}, got {version!r}")
    _check_keys(d, _TOP if version == VERSION else _TOP_V1, source)
    if d["format"] != FORMAT:
        raise ValueError(f"{source}.format: expected {FORMAT!r}, got {d['format']!r}")
    body = {k: v for k, v in d.items() if k != "sha256"}
    digest = hashlib.sha256(_canonical(body).encode()).hexdigest()
    if d["sha256"] != digest:
        raise ValueError(f"{source}.sha256: checksum mismatch (file corrupt or edited by hand)")
    family = d.get("family", "smc")
    if family not in FAMILIES:
        raise ValueError(f"{source}.family: expected one of {tuple(FAMILIES)}, got {family!r}")
    config_type, params_type = FAMILIES[family]
    cfg = d["config"]
    _check_keys(cfg, [f.name for f in dataclasses.fields(config_type)], f"{source}.config",
                _OPTIONAL_CONFIG.get(family, ()))
    config = config_type(**cfg)
    p = d["params"]
    defaults = params_type._field_defaults
    _check_keys(p, params_type._fields, f"{source}.params", tuple(defaults))
    p = {**{k: _enc(val) for k, val in defaults.items()}, **p}  # absent: the default (as it would be written)
    if "centres" in p:  # the number of RBF centres fixes the other shapes of the table
        c = np.asarray(p["centres"], dtype=object)
        if c.ndim != 2 or c.shape[0] != 4:
            raise ValueError(f"{source}.params.centres: expected shape (4, N), got {c.shape}")
    probe = params_type(**{k: (np.asarray(p[k], dtype=object) if k == "centres" else None) for k in params_type._fields})
    shapes = config.shapes(probe)
    vals = {k: jnp.asarray(_dec(f"{source}.params.{k}", p[k], shp, k in _INF_OK)) for k, shp in shapes.items()}
    m = p["model"]
    _check_keys(m, PlantParams._fields, f"{source}.params.model")
    model = PlantParams(**{k: float(_dec(f"{source}.params.model.{k}", m[k], (), False)) for k in PlantParams._fields})
    params = params_type(model=model, **vals)
    config.validate(params, f"{source}.params")
    return Preset(str(d["name"]), f"loaded from {source}", config, params)


def load_gains(path) -> Preset:
    """Read a gains file (``save_gains``; versions 1 and 2) into a checked ``Preset``.

    The schema, the checksum, the shapes of the family's shape table and the parameters
    themselves (as a rollout would check them) are validated before anything is returned.

    Arguments:
      path: the gains file (str or Path).

    Returns:
      ``Preset`` with the file's name, the description ``'loaded from <path>'`` and the config and
      params of its family (params as float64 arrays where x64 is on, else float32; the model as
      Python floats). The file's "base_preset" is not returned.

    Raises:
      ValueError: the file cannot be read or is not JSON, or an entry is unknown, missing, of the
        wrong shape, non-finite or invalid, or the checksum does not match (the file was edited by
        hand); the message names the entry, e.g. ``gains.json.params.G``.

    Examples:
      >>> import pathlib, tempfile, scvjax
      >>> with tempfile.TemporaryDirectory() as d:
      ...     path = pathlib.Path(d) / "gains.json"
      ...     scvjax.save_gains(path, scvjax.get_preset("recommended"))
      ...     pre = scvjax.load_gains(path)
      >>> pre.name, pre.config.switching, pre.params.centres.shape, pre.description.startswith("loaded from")
      ('recommended', 'sat', (4, 9), True)
    """
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise ValueError(f"gains file {path}: cannot be read ({e.strerror})") from None
    try:
        d = json.loads(text)
    except json.JSONDecodeError as e:
        raise ValueError(f"gains file {path}: not valid JSON ({e.msg} at line {e.lineno})") from None
    return gains_from_dict(d, source=str(path))
