import json

import jax

import numpy as np
import pytest

import scvjax
from scvjax.control.gains_io import gains_from_dict, gains_to_dict, load_gains, save_gains


@pytest.mark.parametrize("name", ["paper", "recommended", "recommended_no_rbf"])
def test_round_trip(tmp_path, name):
    pre = scvjax.get_preset(name)
    save_gains(tmp_path / "g.json", pre)
    back = load_gains(tmp_path / "g.json")
    assert back.config == pre.config
    for a, b in zip(jax.tree_util.tree_leaves(pre.params), jax.tree_util.tree_leaves(back.params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def _dict():
    return gains_to_dict(scvjax.get_preset("recommended"))


def _resign(d):
    import hashlib
    from scvjax.control.gains_io import _canonical
    d = dict(d)
    d.pop("sha256", None)
    d["sha256"] = hashlib.sha256(_canonical(d).encode()).hexdigest()
    return d


@pytest.mark.parametrize("mutate,match", [
    (lambda d: d.update(extra=1), r"gains.extra: unknown key"),
    (lambda d: d.pop("params"), r"gains.params: missing key"),
    (lambda d: d["params"].update(G=[[1, 2, 3, 4]]), r"gains.params.G: expected shape \(2, 4\)"),
    (lambda d: d["params"].update(xi=float("nan")), r"gains.params.xi"),
    (lambda d: d["params"].update(widths=[5.0] * 8), r"gains.params.widths: expected shape \(9,\)"),
    (lambda d: d["params"]["model"].update(cx0="a"), r"gains.params.model.cx0: expected a number"),
    (lambda d: d["params"]["model"].pop("V"), r"gains.params.model.V: missing key"),
    (lambda d: d["config"].update(switching="bang"), r"SMCConfig.switching"),
    (lambda d: d["config"].update(colour=1), r"gains.config.colour: unknown key"),
    (lambda d: d["params"].update(Gamma=[[1.0, 0.0], [0.0, -1.0]]), r"Gamma: must be symmetric positive definite"),
])
def test_schema_errors_name_the_path(mutate, match):
    d = json.loads(json.dumps(_dict()))
    mutate(d)
    with pytest.raises(ValueError, match=match):
        gains_from_dict(_resign(d))


def test_checksum_detects_edits(tmp_path):
    d = _dict()
    d["params"]["xi"] = 0.2
    p = tmp_path / "g.json"
    p.write_text(json.dumps(d))
    with pytest.raises(ValueError, match="sha256: checksum mismatch"):
        load_gains(p)


def test_truncated_and_missing_files(tmp_path):
    p = tmp_path / "g.json"
    save_gains(p, scvjax.get_preset("paper"))
    p.write_text(p.read_text()[:100])
    with pytest.raises(ValueError, match="not valid JSON"):
        load_gains(p)
    with pytest.raises(ValueError, match="cannot be read"):
        load_gains(tmp_path / "nope.json")
