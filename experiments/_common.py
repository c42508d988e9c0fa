"""Helpers shared by the experiments (output helpers re-exported from ``scvjax.outputs``, where
``tuning`` uses them too; and checks of flags and scenarios several CLIs share). The command-line kit
(the shared flags, the start-up switch, the recorded command and manifest) is ``experiments._cli``."""
from __future__ import annotations

import gc
import json
import math

import numpy as np

from scvjax.outputs import (check_out_dir, check_out_file, refuse_overwrite, save_figure, to_jsonable,  # noqa: F401
                            write_atomic, write_json)

# the trim checks live in scvjax.study.feasibility, where tuning uses them too
from scvjax.study.feasibility import INPUTS, trim_limit_message, trim_within_limits  # noqa: E402,F401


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


def check_scenario_trim(sc, parser) -> None:
    """Refuse, before any work, a scenario whose nominal level trim lies beyond its servo limits."""
    _, u0 = sc.initial_state()
    msg = trim_limit_message(sc, u0, "the nominal plant")
    if msg is not None:
        parser.error(msg)


def release_compiled() -> None:
    """Drop the compiled programs this process holds (``jax.clear_caches``), between the
    independent parts of a long study (one family of a comparison).

    XLA's CPU backend maps the code of every executable it compiles into the process, and a
    process that keeps compiling exhausts Linux's per-process map limit (``vm.max_map_count``,
    65,530 by default): LLVM then fails with "Cannot allocate memory" and the process dies, with
    gigabytes of RAM still free. A comparison on ``sensed`` adds about 8,500 maps per family, so
    its ninth family died there. Programs needed again come back from the persistent compilation
    cache (``scvjax.compile_cache``) in well under their compile time."""
    import jax
    jax.clear_caches()
    gc.collect()
