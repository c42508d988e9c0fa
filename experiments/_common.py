"""Helpers shared by the experiments (output helpers re-exported from ``scvjax.outputs``, where
``tuning`` uses them too; and checks of flags and scenarios several CLIs share)."""
from __future__ import annotations

import json
import math

import numpy as np

from scvjax.outputs import (check_out_dir, check_out_file, refuse_overwrite, save_figure, to_jsonable,  # noqa: F401
                            write_atomic, write_json)

INPUTS = ("fin", "cavitator")


def check_grid(g, parser) -> None:
    """--grid CX0_LO CX0_HI N_CX0 D_LO D_HI N_D (a parser error naming the constraint otherwise)."""
    if not (g[0] < g[1] and g[0] > -1 and g[2] >= 2 and g[3] <= g[4] and g[5] >= 1 and float(g[2]).is_integer()
            and float(g[5]).is_integer()):
        parser.error(f"--grid: need CX0_LO < CX0_HI, CX0_LO > -1, integer N_CX0 >= 2, D_LO <= D_HI, integer N_D >= 1; "
                     f"got {g}")


def read_json(path, parser, flag: str):
    """The JSON in ``path``, or a parser error naming ``flag`` and why it cannot be read."""
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as e:
        parser.error(f"{flag}: cannot read {path} ({e})")


def _ceil_sig(x: float, digits: int = 3) -> float:
    """``x`` rounded up to ``digits`` significant digits (a limit quoted as "at least" must suffice)."""
    if x <= 0 or not math.isfinite(x):
        return x
    e = math.floor(math.log10(x)) - digits + 1
    return math.ceil(x / 10.0 ** e - 1e-9) * 10.0 ** e


def trim_within_limits(sc, u0) -> np.ndarray:
    """(n,) bool: whether each start's trim inputs ``u0`` (..., 2) lie within the scenario's servo limits."""
    a = np.abs(np.asarray(u0, float)).reshape(-1, 2)
    if not sc.actuators:
        return np.ones(a.shape[0], bool)
    return np.all(a <= np.asarray(sc.u_max, float) * (1 + 1e-12), axis=-1)


def trim_limit_message(sc, u0, what: str) -> str | None:
    """One line naming the Scenario field, the value needed and the value given, when the level trim
    ``u0`` (..., 2) of ``what`` (e.g. "the nominal plant", "the Monte Carlo samples") lies beyond the
    servo amplitude limit ``Scenario.u_max`` (the servos start at the trim: such a run cannot start);
    None when it lies within (or the scenario has no actuators)."""
    if not sc.actuators:
        return None
    a = np.abs(np.asarray(u0, float)).reshape(-1, 2)
    U = np.asarray(sc.u_max, float)
    bad = a > U * (1 + 1e-12)
    if not bad.any():
        return None
    i = int(np.argmax(bad.any(axis=0)))  # the first input over its limit
    need = float(a[:, i].max())
    n_bad = int(bad[:, i].sum())
    where = what if a.shape[0] == 1 else f"{n_bad} of {a.shape[0]} {what}"
    return (f"scenario {sc.name}: Scenario.u_max[{i}] ({INPUTS[i]}) is {U[i]:.4g} rad, but the level trim of {where} "
            f"needs up to {need:.4g} rad; give u_max[{i}] >= {_ceil_sig(need):.3g} rad"
            + ("" if a.shape[0] == 1 else " (or narrow the uncertainty)"))


def check_scenario_trim(sc, parser) -> None:
    """Refuse, before any work, a scenario whose nominal level trim lies beyond its servo limits."""
    _, u0 = sc.initial_state()
    msg = trim_limit_message(sc, u0, "the nominal plant")
    if msg is not None:
        parser.error(msg)
