"""A tqdm progress bar as a callback of ``tuning.train.tune`` (the tuner itself prints nothing).

    bar = ProgressBar(total=cfg.steps)
    tune(cfg, out, on_progress=bar)   # one call per finished step with its history entry
    bar.close()

The description says that the first step compiles until it is done (compilation can take a
minute, and a bar sitting at 0 % without a word looks like a hang).
"""
from __future__ import annotations


class ProgressBar:
    """A tqdm bar over a run's steps, called with each history entry (``tune(..., on_progress=bar)``).

    Its postfix shows the loss, the gradient norm and the diverged samples of the step (and the
    validation's with one); for an entry of several runs (``tuning.pareto``: lists of K values) the
    best loss, the diverged samples summed and the runs still active. Needs ``tqdm``.

    Arguments:
      total: the run's steps (``cfg.steps``).
      initial: the steps already done (a resumed run's).
      desc: the bar's label.
    """

    def __init__(self, total: int, initial: int = 0, desc: str = "tuning"):
        from tqdm.auto import tqdm
        self._desc = desc
        self._bar = tqdm(total=total, initial=initial, desc=f"{desc} (first step compiles)", unit="step",
                         dynamic_ncols=True)
        self._first = True

    def __call__(self, entry: dict) -> None:
        if self._first:
            self._bar.set_description(self._desc)
            self._first = False
        if isinstance(entry.get("loss"), list):  # several runs in one step (tuning.pareto): the best, the sums
            losses = [x for x in entry["loss"] if x is not None and x == x]
            post = dict(best_loss=f"{min(losses):.4g}" if losses else "n/a", div=sum(entry.get("diverged") or []))
            if "active" in entry:
                post["active"] = f"{sum(entry['active'])}/{len(entry['active'])}"
            self._bar.set_postfix(**post)
            self._bar.update(1)
            return
        post = dict(loss="n/a" if entry.get("loss") is None else f"{entry['loss']:.4g}",
                    gnorm="n/a" if entry.get("grad_norm") is None else f"{entry['grad_norm']:.3g}",
                    div=entry.get("diverged"))
        if "val_cost" in entry:
            post["val_div"] = entry["val_diverged"]
        self._bar.set_postfix(**post)
        self._bar.update(1)

    def close(self) -> None:
        """Close the bar (after the run)."""
        self._bar.close()
