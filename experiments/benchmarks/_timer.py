"""The benchmarks' one timer: every timed call is waited for (``jax.block_until_ready``) and timed
with ``time.perf_counter``; a measurement is the median of ``repeats`` timed calls after ``warmup``
untimed ones (the first call compiles).

* ``time_calls(fns, *args, repeats, warmup)``: the times of each callable of ``fns`` (a dict, or one
  callable), called alternately in every round, so that a change of the machine's load hits all of them;
* ``median_time(f, *args, repeats, warmup)``: the median of one callable's times;
* ``median(times)``: the median of a list of times (a child process's, say);
* ``stopwatch(f, *args, **kw)``: one call, waited for: (its result, its seconds), for what runs once
  (a compilation, a whole sweep, a subprocess);
* ``Laps()``: a lap timer for a run that reports its own steps (a progress callback that waits for
  each step's result): ``mark()`` at each step, ``intervals()`` the seconds between marks.

It imports nothing of this repository (``benchmark_grad.py``, run from another checkout's path,
imports it as a sibling file) and JAX only when called.
"""
from __future__ import annotations

import statistics
import time

__all__ = ["time_calls", "median_time", "median", "stopwatch", "Laps"]


def _wait(x):
    import jax
    return jax.block_until_ready(x)


def stopwatch(f, *args, **kw):
    """(f(*args, **kw), seconds): one call, timed until its result is ready."""
    t0 = time.perf_counter()
    out = _wait(f(*args, **kw))
    return out, time.perf_counter() - t0


def time_calls(fns, *args, repeats: int, warmup: int = 1) -> dict:
    """{name: [seconds of each of the ``repeats`` timed calls]} of the callables in ``fns`` (a dict
    name -> callable; one callable is {"f": f}), each called with ``args``. Each is first called
    ``warmup`` times untimed; then every round calls each once, in order (alternating)."""
    if callable(fns):
        fns = {"f": fns}
    if repeats < 1 or warmup < 0:
        raise ValueError(f"repeats >= 1 and warmup >= 0, got {repeats} and {warmup}")
    for f in fns.values():
        for _ in range(warmup):
            _wait(f(*args))
    times = {k: [] for k in fns}
    for _ in range(repeats):
        for k, f in fns.items():
            times[k].append(stopwatch(f, *args)[1])
    return times


def median(times) -> float:
    """The median of a list of times, s."""
    return float(statistics.median(times))


def median_time(f, *args, repeats: int, warmup: int = 1) -> float:
    """The median of ``repeats`` timed calls of ``f(*args)`` after ``warmup`` untimed ones, s."""
    return median(time_calls(f, *args, repeats=repeats, warmup=warmup)["f"])


class Laps:
    """A lap timer: started when made; ``mark()`` records a time (call it where a step is done and
    waited for, e.g. in a progress callback); ``intervals()`` gives the seconds between consecutive
    marks, the first from the start."""

    def __init__(self):
        self._marks = [time.perf_counter()]

    def mark(self, *_):
        """Record a lap (any arguments, e.g. a callback's, are ignored)."""
        self._marks.append(time.perf_counter())

    def intervals(self) -> list:
        """The laps, s: one per ``mark()``."""
        return [b - a for a, b in zip(self._marks, self._marks[1:])]
