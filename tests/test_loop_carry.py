"""The closed loop's scan carry (``scvjax.sim.loop.LoopCarry``): its documented fields, and what a frozen
sample carries and records (its last valid step's values; before step 0, zeros and the initial input).

The bit-for-bit equality of the rollouts with those of the code before the carry had names is checked by
``tests/test_sensing.py::test_without_sensors_the_rollouts_are_those_before_sensing_existed``.
"""
import dataclasses
import inspect

import jax.numpy as jnp
import numpy as np

import scvjax
from scvjax.sim.loop import LoopCarry
from scvjax.study.scenario import get_scenario

FIELDS = ("x", "cs", "delta", "diverged", "diverged_step", "acc", "last_out", "sensing", "seen")


def test_the_carry_has_its_fields_in_order_each_with_a_comment():
    # the order is the scan's order of leaves: changing it changes the compiled program
    assert LoopCarry._fields == FIELDS
    assert LoopCarry._field_defaults == {"sensing": None, "seen": None}
    src = inspect.getsource(LoopCarry).splitlines()
    for f in FIELDS:
        line = next(ln for ln in src if ln.strip().startswith(f"{f}:"))
        assert "#" in line and line.split("#", 1)[1].strip(), f"LoopCarry.{f} has no comment"


def _first_step_fails(sim):
    # a z bound the first step leaves (w = 2 m/s moves z by ~2 mm in 1 ms) while x0 (z = 0) lies inside it
    b = list(sim.state_bound)
    b[0] = 1e-6
    return dataclasses.replace(sim, state_bound=tuple(b))


def test_a_run_failing_at_step_0_records_zeros_and_the_initial_input():
    pre = scvjax.get_preset("paper")
    sim = _first_step_fails(scvjax.SimConfig(horizon=0.005))
    out = scvjax.rollout(scvjax.PlantParams(), pre.params, config=pre.config, sim=sim)
    assert bool(out.diverged) and int(out.diverged_step) == 0
    np.testing.assert_array_equal(np.asarray(out.x), np.broadcast_to(np.asarray(scvjax.PAPER_X0), (6, 4)))
    np.testing.assert_array_equal(np.asarray(out.u), 0.0)  # no actuator: the initial input is 0
    np.testing.assert_array_equal(np.asarray(out.u_cmd), 0.0)
    # with servos, the initial input is their initial position
    sc = get_scenario("admissible")
    plant = scvjax.PlantParams()
    x0, u0 = sc.initial_state(plant)
    x0 = jnp.asarray(x0).at[2].set(2.0)  # moving, so that the first step leaves the z bound
    out = scvjax.rollout(plant, pre.params, x0, reference=sc.reference(), actuator=sc.actuator(u0),
                         config=pre.config, sim=_first_step_fails(sc.sim(horizon=0.005)))
    assert bool(out.diverged) and int(out.diverged_step) == 0
    np.testing.assert_array_equal(np.asarray(out.u), np.broadcast_to(np.asarray(u0), (5, 2)))
    np.testing.assert_array_equal(np.asarray(out.u_cmd), np.broadcast_to(np.asarray(u0), (5, 2)))


def test_a_frozen_run_keeps_recording_its_last_valid_step():
    pre = scvjax.get_preset("paper")  # diverges within 0.1 s
    out = scvjax.rollout(scvjax.PlantParams(), pre.params, config=pre.config, sim=scvjax.SimConfig(horizon=0.1),
                         disturbance=scvjax.planing_disturbance(0.1))
    k = int(out.diverged_step)
    assert bool(out.diverged) and 0 < k < 90
    x, u, u_cmd = (np.asarray(a) for a in (out.x, out.u, out.u_cmd))
    np.testing.assert_array_equal(x[k + 1:], np.broadcast_to(x[k], x[k + 1:].shape))
    # the failed step k and every later one record the output of step k - 1, the last valid one
    np.testing.assert_array_equal(u[k:], np.broadcast_to(u[k - 1], u[k:].shape))
    np.testing.assert_array_equal(u_cmd[k:], np.broadcast_to(u_cmd[k - 1], u_cmd[k:].shape))
    assert not np.array_equal(u[k - 1], u[k - 2])  # (it moved until then)
    rec = out.trajectory.controller
    s, M2 = np.asarray(rec.s), np.asarray(rec.M2_hat)
    np.testing.assert_array_equal(s[k:], np.broadcast_to(s[k - 1], s[k:].shape))  # from the output
    np.testing.assert_array_equal(M2[k:], np.broadcast_to(M2[k], M2[k:].shape))  # from the state at t_k, frozen
