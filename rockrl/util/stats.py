"""Statistics for reports: success-rate confidence intervals, summaries, the paper's smoothing."""

from __future__ import annotations

import math
from collections import deque
from typing import Iterable

import numpy as np

Z95 = 1.959963984540054  # two-sided 95 % standard-normal quantile, Phi^-1(0.975)


def wilson_interval(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion (default 95 %).

    centre = (p + z^2/2n) / (1 + z^2/n), half = z sqrt(p(1-p)/n + z^2/4n^2) / (1 + z^2/n), p = k/n.
    Unlike the normal (Wald) interval it stays inside [0, 1] and is not degenerate at k = 0 or k = n,
    which matters for the small episode counts of evaluation. n = 0 gives (0, 1): no information.
    """
    if n < 0 or successes < 0 or successes > n:
        raise ValueError(f"wilson_interval: need 0 <= successes <= n, got {successes}/{n}")
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def mean_std(values: Iterable[float]) -> tuple[float, float]:
    """Mean and sample standard deviation (ddof=1; 0 for one value; nan for none), ignoring NaNs."""
    x = np.asarray([v for v in values], dtype=float)
    x = x[np.isfinite(x)]
    if x.size == 0:
        return float("nan"), float("nan")
    return float(x.mean()), float(x.std(ddof=1)) if x.size > 1 else 0.0


def ema_smooth(values: Iterable[float], weight: float = 0.9) -> np.ndarray:
    """The paper's smoothing s(0) = x(0), s(t) = w s(t-1) + (1-w) x(t) (NaNs carry s forward)."""
    x = np.asarray(list(values), dtype=float)
    out = np.full_like(x, np.nan)
    s = math.nan
    for i, v in enumerate(x):
        if math.isfinite(v):
            s = v if not math.isfinite(s) else weight * s + (1 - weight) * v
        out[i] = s
    return out


class EpisodeWindow:
    """Rolling statistics over the most recent ``size`` finished episodes (the paper uses 100)."""

    def __init__(self, size: int = 100):
        self.size = int(size)
        self.records: dict[str, deque] = {}
        self.total = 0

    def add(self, **columns) -> None:
        """Add a batch of finished episodes, one array per metric (all the same length)."""
        lengths = {len(np.atleast_1d(v)) for v in columns.values()}
        if not lengths or lengths == {0}:
            return
        for k, v in columns.items():
            self.records.setdefault(k, deque(maxlen=self.size)).extend(np.atleast_1d(np.asarray(v, dtype=float)).tolist())
        self.total += lengths.pop()

    def mean(self, key: str) -> float:
        d = self.records.get(key)
        if not d:
            return float("nan")
        x = np.asarray(d, dtype=float)
        x = x[np.isfinite(x)]
        return float(x.mean()) if x.size else float("nan")

    def state_dict(self) -> dict:
        return {"size": self.size, "total": self.total, "records": {k: list(v) for k, v in self.records.items()}}

    def load_state_dict(self, state: dict) -> None:
        self.size = int(state["size"])
        self.total = int(state["total"])
        self.records = {k: deque(v, maxlen=self.size) for k, v in state["records"].items()}


def validation_stability(wall_s: Iterable[float], success: Iterable[float], high: float = 0.85,
                         low: float = 0.80) -> dict:
    """A run's validations (wall clock in s, success in [0, 1], in order): the best, the first reading >= ``high`` and
    the lowest after it; ``stable`` is whether, once a validation read >= ``high``, none later read below ``low``
    (None where none reached ``high``, or none came after the first that did: nothing to judge)."""
    t = np.asarray(list(wall_s), dtype=float)
    v = np.asarray(list(success), dtype=float)
    if t.shape != v.shape:
        raise ValueError(f"validation_stability: {t.size} times for {v.size} readings")
    out = {"validations": int(v.size), "best": float(v.max()) if v.size else math.nan,
           "best_wall_s": float(t[np.argmax(v)]) if v.size else math.nan, "first_high_wall_s": None,
           "lowest_after_high": None, "stable": None}
    reached = np.nonzero(v >= high)[0]
    if reached.size:
        k = int(reached[0])
        after = v[k + 1:]
        out["first_high_wall_s"] = float(t[k])
        out["lowest_after_high"] = float(after.min()) if after.size else None
        out["stable"] = bool((after >= low).all()) if after.size else None
    return out
