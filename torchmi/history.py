"""Training histories shared by every fit in torchmi (EM, least squares, gradient descent)."""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path


@dataclass
class FitHistory:
    """Per-iteration record of a fit, so that EM and gradient descent can be compared.

    Every list has one entry per iteration that was run (entries that a fit does not compute are
    left out of that list altogether, so a list is either empty or full length).

    Attributes:
        loglik: mean log-likelihood per point of the objective the fit maximises (EM with a
            Gaussian gate: the joint ``log p(x, t)``; gradient fits: what they maximise).
        cond_loglik: mean conditional log-likelihood ``log p(t | x)`` per point.
        rmse: root-mean-square error of the model's prediction against the given targets.
        loss: the loss a gradient fit minimises (e.g. mean squared error of a rollout).
        seconds: cumulative wall-clock time since the fit started, in seconds.
        success: a policy's held-out success rate (policy learning).
        trials: cumulative trials (episodes) used so far (policy learning).
        events: human-readable notes (e.g. ``"iter 12: component 3 collapsed, re-initialised"``).
        method: name of the fitting method (``"em"``, ``"adam"``, ``"lbfgs"``, ``"lstsq"`` ...).
        converged: whether the stopping tolerance was reached before ``n_iter``.
    """

    loglik: list[float] = field(default_factory=list)
    cond_loglik: list[float] = field(default_factory=list)
    rmse: list[float] = field(default_factory=list)
    loss: list[float] = field(default_factory=list)
    seconds: list[float] = field(default_factory=list)
    success: list[float] = field(default_factory=list)
    trials: list[float] = field(default_factory=list)
    events: list[str] = field(default_factory=list)
    method: str = ""
    converged: bool = False

    _COLUMNS = ("loglik", "cond_loglik", "rmse", "loss", "seconds", "success", "trials")

    def record(self, **values: float) -> None:
        """Append one iteration's values, e.g. ``hist.record(loglik=-1.2, seconds=0.01)``."""
        for key, value in values.items():
            if key not in self._COLUMNS:
                raise ValueError(f"record: unknown column {key!r}; expected one of {self._COLUMNS}")
            getattr(self, key).append(float(value))

    @property
    def n_iter(self) -> int:
        """Number of iterations recorded."""
        return max((len(getattr(self, c)) for c in self._COLUMNS), default=0)

    def columns(self) -> dict[str, list[float]]:
        """The non-empty per-iteration columns."""
        return {c: list(getattr(self, c)) for c in self._COLUMNS if getattr(self, c)}

    def final(self, column: str) -> float:
        """Last recorded value of ``column`` (NaN if none)."""
        values = getattr(self, column)
        return values[-1] if values else math.nan

    def to_csv(self, path: str | Path) -> None:
        """Write the per-iteration columns as CSV with an ``iteration`` column."""
        cols = self.columns()
        with open(path, "w", newline="") as fh:
            writer = csv.writer(fh)
            writer.writerow(["iteration", *cols])
            for i in range(self.n_iter):
                writer.writerow([i + 1, *(v[i] if i < len(v) else "" for v in cols.values())])
