"""Helpers shared by the experiments (re-exported from ``scvjax.outputs``, where ``tuning`` uses them too)."""
from __future__ import annotations

from scvjax.outputs import check_out_dir, save_figure, to_jsonable, write_atomic, write_json  # noqa: F401
