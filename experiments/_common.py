"""Helpers shared by the experiments (re-exported from ``scvjax.outputs``, where ``tuning`` uses them too)."""
from __future__ import annotations

from scvjax._io import write_atomic  # noqa: F401  (re-exported for the experiments)
from scvjax.outputs import check_out_dir, save_figure, to_jsonable, write_json  # noqa: F401
