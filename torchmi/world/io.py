"""Recorded throws: plain CSV and Qualisys/OptiTrack-style TSV exports, cut into free flights."""

from __future__ import annotations

import math
import os
from importlib import resources
from pathlib import Path

import numpy as np
import torch

from .._validation import check_int, check_positive
from ..errors import DataFormatError
from .trajectories import BallTrajectories

_UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001}


def _float(text: str, path: Path, lineno: int, what: str) -> float:
    text = text.strip()
    if text == "" or text.lower() == "nan":
        return math.nan
    try:
        return float(text)
    except ValueError:
        raise DataFormatError(f"{path}:{lineno}: {what}: expected a number, got {text!r}") from None


def _read_csv(path: Path, lines: list[str]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    header = [h.strip().lower() for h in lines[0].split(",")]
    if header != ["throw", "t", "x", "y", "z"]:
        raise DataFormatError(f"{path}:1: expected the header 'throw,t,x,y,z', got {lines[0]!r}")
    ids, rows = [], []
    for lineno, line in enumerate(lines[1:], start=2):
        if not line.strip():
            continue
        fields = line.split(",")
        if len(fields) != 5:
            raise DataFormatError(f"{path}:{lineno}: expected 5 comma-separated fields "
                                  f"throw,t,x,y,z, got {len(fields)}: {line!r}")
        try:
            ids.append(int(fields[0]))
        except ValueError:
            raise DataFormatError(f"{path}:{lineno}: throw: expected an integer id, "
                                  f"got {fields[0]!r}") from None
        t = _float(fields[1], path, lineno, "t")
        if math.isnan(t) or math.isinf(t):
            raise DataFormatError(f"{path}:{lineno}: t: expected a finite time, got {fields[1]!r}")
        rows.append([t] + [_float(f, path, lineno, c)
                           for f, c in zip(fields[2:], "xyz", strict=True)])
        if any(math.isinf(v) for v in rows[-1]):
            raise DataFormatError(f"{path}:{lineno}: expected finite values, got {line!r}")
        if len(ids) > 1 and ids[-1] == ids[-2] and t <= rows[-2][0]:
            raise DataFormatError(f"{path}:{lineno}: t: times of throw {ids[-1]} must increase, "
                                  f"got {t} after {rows[-2][0]}")
    if not rows:
        raise DataFormatError(f"{path}:2: no data rows after the header")
    data = np.asarray(rows, dtype=np.float64)
    return np.asarray(ids), data[:, 0], data[:, 1:]


def _read_qualisys(path: Path, lines: list[str], marker: str | None
                   ) -> tuple[float, np.ndarray, np.ndarray]:
    meta: dict[str, list[str]] = {}
    start = None
    for lineno, line in enumerate(lines, start=1):
        if line.startswith("Frame\t"):
            start = lineno
            break
        key, *vals = line.rstrip("\n").split("\t")
        meta[key.strip()] = vals
    if start is None or "NO_OF_MARKERS" not in meta:
        raise DataFormatError(f"{path}:1: expected a Qualisys TSV export (NO_OF_MARKERS ... then a "
                              "'Frame\\tTime' header row)")
    n_markers = int(meta["NO_OF_MARKERS"][0])
    names = [n.strip() for n in meta.get("MARKER_NAMES", [])][:n_markers]
    names += [""] * (n_markers - len(names))
    if marker is None:
        cols = [i for i, n in enumerate(names) if n == ""]
        if not cols:
            raise DataFormatError(f"{path}: no unlabelled marker columns hold a ball; pass marker=")
    elif marker in names:
        cols = [names.index(marker)]
    else:
        raise ValueError(f"marker: {marker!r} is not among the file's markers {names}")
    width = 2 + 3 * n_markers
    rows = []
    for lineno, line in enumerate(lines[start:], start=start + 1):
        if not line.strip():
            continue
        fields = [f for f in line.rstrip("\n").split("\t")]
        while len(fields) > width and fields[-1].strip() == "":
            fields.pop()
        if len(fields) != width:
            raise DataFormatError(f"{path}:{lineno}: expected {width} tab-separated fields "
                                  f"(frame, time, {n_markers} markers x 3), got {len(fields)}")
        rows.append([_float(f, path, lineno, "value") for f in fields])
    data = np.asarray(rows, dtype=np.float64)
    if not np.isfinite(data).all():
        bad = int(np.argwhere(~np.isfinite(data).all(1))[0, 0])
        raise DataFormatError(f"{path}:{start + 1 + bad}: missing value (empty cell) in a frame")
    xyz = data[:, 2:].reshape(len(data), n_markers, 3)[:, cols]
    seen = (xyz != 0).any(-1)
    # one visible ball column per frame: take it; none or several (ambiguous) -> missing frame
    single = seen.sum(-1) == 1
    pos = np.where(single[:, None], xyz[np.arange(len(xyz)), seen.argmax(-1)], np.nan)
    return float(meta.get("FREQUENCY", ["nan"])[0]), data[:, 1], pos


def _sg_second_derivative(h: int, dt: float) -> np.ndarray:
    k = np.arange(-h, h + 1, dtype=np.float64)
    return 2.0 * np.linalg.pinv(np.stack([np.ones_like(k), k, k**2], 1))[2] / dt**2


def _parabola_max_residual(t: np.ndarray, pos: np.ndarray, seen: np.ndarray,
                           starts: np.ndarray, ends: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares parabola ``p(t) = c0 + c1 t + c2 t^2`` (per axis) on each window.

    ``t (L,)``, ``pos (L, 3)``, ``seen (L,)``; ``starts, ends (W,)`` index windows ``[s, e)``.
    The normal equations come from prefix sums of the moments, so all W windows are fitted at
    once. Returns the residual distance of every frame to each window's parabola ``(W, L)``
    (inf where unseen) and each window's largest residual over its own seen frames ``(W,)``.
    """
    tc = t - t.mean()  # centred: keeps the t^4 moments well conditioned
    w = seen.astype(t.dtype)
    p = np.where(seen[:, None], pos, 0.0)
    powers = tc[:, None] ** np.arange(5)  # (L, 5)
    m = np.concatenate([np.zeros((1, 5)), np.cumsum(w[:, None] * powers, 0)])  # (L+1, 5)
    b = np.concatenate([np.zeros((1, 3, 3)),
                        np.cumsum(powers[:, :3, None] * p[:, None, :], 0)])  # (L+1, 3, 3)
    mw = m[ends] - m[starts]
    k = np.arange(3)
    coef = np.linalg.solve(mw[:, k[:, None] + k[None, :]], b[ends] - b[starts])  # (W, 3, 3)
    res = np.linalg.norm(np.einsum("lk,wkd->wld", powers[:, :3], coef) - pos, axis=-1)
    res = np.where(seen, res, np.inf)
    inside = (np.arange(len(t)) >= starts[:, None]) & (np.arange(len(t)) < ends[:, None])
    worst = np.where(inside & seen, res, 0.0).max(-1)
    return res, worst


def _ballistic_window(t: np.ndarray, pos: np.ndarray, seen: np.ndarray, seed: tuple[int, int],
                      fit_tol: float, search: int) -> tuple[int, int]:
    """The longest window ``[s, e)`` around ``seed`` that one parabola fits within ``fit_tol``.

    Frames of one bridged run ``t (L,)``, ``pos (L, 3)``, ``seen (L,)``. First a fixed-point
    iteration: fit the window, keep the contiguous frames around the seed closer than
    ``fit_tol`` to the fit (this trims the hand's push before release and grows the arc to its
    contact ends); then every start and end within ``search`` frames of that window is tried at
    once and the longest window whose own fit stays within ``fit_tol`` wins.
    """
    s, e = seed
    centre = (s + e) // 2
    idx = np.arange(len(t))
    for _ in range(20):  # converges in a few steps; the cap guards against a 2-cycle
        res, _ = _parabola_max_residual(t, pos, seen, np.array([s]), np.array([e]))
        bad = (res[0] > fit_tol) & seen
        ns = int(idx[:centre][bad[:centre]].max(initial=-1)) + 1
        ne = int(idx[centre:][bad[centre:]].min(initial=len(t)))
        if (ns, ne) == (s, e):
            break
        s, e = ns, ne
    lo, hi = max(s - search, 0), min(e + search, len(t))
    starts, ends = np.meshgrid(np.arange(lo, min(s + search, centre) + 1),
                               np.arange(max(e - search, centre + 1), hi + 1), indexing="ij")
    starts, ends = starts.ravel(), ends.ravel()
    _, worst = _parabola_max_residual(t[lo:hi], pos[lo:hi], seen[lo:hi], starts - lo, ends - lo)
    n_seen = np.concatenate([[0], np.cumsum(seen)])
    # longest fitting window (most seen frames), ties to the tighter fit; the iterate always fits
    score = np.where(worst <= fit_tol, n_seen[ends] - n_seen[starts], -1e9) - worst / (4 * fit_tol)
    best = int(np.argmax(score))
    if worst[best] > fit_tol:
        return s, e
    return int(starts[best]), int(ends[best])


def _cut_arcs(t: np.ndarray, pos: np.ndarray, max_gap: int, min_duration: float,
              gravity: float, accel_tol: float, window: float, fit_tol: float
              ) -> list[np.ndarray]:
    """Frame indices of free-flight arcs.

    Seeds are runs where the Savitzky-Golay acceleration (quadratic over ``window`` s) is within
    ``accel_tol`` of ``(0, 0, -g)``; this test alone passes the hand's push before release (it
    decelerates at nearly g) and misses the ends by the smoothing window, so each seed's middle
    half is grown/trimmed to the longest window that a single parabola fits within ``fit_tol``
    (:func:`_ballistic_window`). Gaps up to ``max_gap`` frames are bridged; longer gaps end an arc.
    """
    seen = np.isfinite(pos).all(-1)
    if seen.sum() < 3:
        return []
    dt = float(np.median(np.diff(t)))
    idx = np.arange(len(t))
    filled = np.stack([np.interp(idx, idx[seen], pos[seen, d]) for d in range(3)], -1)
    # runs of frames not separated by a gap longer than max_gap
    gap_len = np.zeros(len(t), dtype=int)
    miss_runs = np.diff(np.concatenate([[0], (~seen).astype(int), [0]]))
    for s, e in zip(np.flatnonzero(miss_runs == 1), np.flatnonzero(miss_runs == -1), strict=True):
        gap_len[s:e] = e - s
    inside = seen | (gap_len <= max_gap)
    inside[: np.argmax(seen)] = False
    inside[len(t) - np.argmax(seen[::-1]):] = False
    run_id = np.cumsum(np.diff(np.concatenate([[0], inside.astype(int)])) == 1)
    h = max(int(round(window / dt / 2)), 2)
    kern = _sg_second_derivative(h, dt)[::-1]
    acc = np.stack([np.convolve(filled[:, d], kern, mode="same") for d in range(3)], -1)
    run_ok = np.convolve(inside.astype(int), np.ones(2 * h + 1, dtype=int), "same") == 2 * h + 1
    free = run_ok & (np.linalg.norm(acc - np.array([0.0, 0.0, -gravity]), axis=-1) < accel_tol)
    edges = np.diff(np.concatenate([[0], free.astype(int), [0]]))
    seeds = list(zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1), strict=True))
    arcs: list[np.ndarray] = []
    for k, (s, e) in enumerate(seeds):  # one small fit per seed, i.e. per flight
        # the arc may reach up to its neighbours' seeds, never past a long gap
        lo = max(seeds[k - 1][1] if k else 0, int(np.argmax(run_id == run_id[s])))
        hi = min(seeds[k + 1][0] if k + 1 < len(seeds) else len(t),
                 len(t) - int(np.argmax(run_id[::-1] == run_id[s])))
        q = (e - s) // 4
        s, e = _ballistic_window(t[lo:hi], pos[lo:hi], seen[lo:hi],
                                 (s + q - lo, e - q - lo), fit_tol, 2 * h)
        s, e = s + lo, e + lo
        while s < e and not seen[s]:
            s += 1
        while e > s and not seen[e - 1]:
            e -= 1
        if e > s and t[e - 1] - t[s] >= min_duration and (not arcs or s >= arcs[-1][-1] + 1):
            arcs.append(np.arange(s, e))
    return arcs


def _pad(groups: list[tuple[np.ndarray, np.ndarray]], dtype: torch.dtype | None
         ) -> BallTrajectories:
    T = max(len(tt) for tt, _ in groups)
    n = len(groups)
    t = np.zeros((n, T))
    pos = np.zeros((n, T, 3))
    mask = np.zeros((n, T), dtype=bool)
    for i, (tt, pp) in enumerate(groups):  # file parsing: one group per recorded throw
        L = len(tt)
        t[i, :L] = tt
        t[i, L:] = tt[-1] + (np.arange(1, T - L + 1) * (tt[-1] - tt[0]) / max(L - 1, 1))
        ok = np.isfinite(pp).all(-1)
        pos[i, :L] = np.where(ok[:, None], pp, 0.0)
        pos[i, L:] = pos[i, L - 1] if ok[-1] else 0.0
        mask[i, :L] = ok
    dtype = dtype or torch.get_default_dtype()
    return BallTrajectories(torch.as_tensor(t, dtype=dtype), torch.as_tensor(pos, dtype=dtype),
                            torch.as_tensor(mask))


def load_throws(path: str | Path, *, units: str | None = None, split_arcs: bool | None = None,
                marker: str | None = None, max_gap: int = 3, min_duration: float = 0.15,
                gravity: float = 9.81, accel_tol: float = 3.0, window: float = 0.1,
                fit_tol: float = 0.0045, dtype: torch.dtype | None = None) -> BallTrajectories:
    """Load recorded ball flights as a padded :class:`BallTrajectories`.

    Formats (detected from the first line):
        * CSV with header ``throw,t,x,y,z`` (seconds, metres by default). Empty or ``nan``
          coordinates are missing frames (masked out); each throw keeps its own clock.
        * Qualisys TSV export (``NO_OF_MARKERS`` ... header lines, a ``Frame  Time ...`` row,
          then frames; millimetres by default; ``0.000`` means the marker was not seen). The ball
          is the unlabelled marker column that sees it (it may hop between columns), or the
          column named ``marker``; frames where none or several see a ball are missing.

    Args:
        path: the file.
        units: ``"m"``, ``"cm"`` or ``"mm"`` (default: m for CSV, mm for TSV).
        split_arcs: cut into free-flight arcs at bounces, catches and gaps longer than
            ``max_gap`` frames (default: True for TSV, False for CSV); each arc's clock starts at 0.
        max_gap: longest run of missing frames kept inside an arc (as masked samples).
        min_duration: shortest arc kept, seconds.
        gravity, accel_tol, window: a flight is seeded where the Savitzky-Golay acceleration
            (quadratic fit over ``window`` seconds) lies within ``accel_tol`` m/s^2 of
            ``(0, 0, -gravity)``.
        fit_tol: metres; each seed becomes the longest window around it that one least-squares
            parabola per axis fits to within ``fit_tol`` at every frame. This trims the hand's
            push before release (it decelerates at nearly g, so the acceleration test passes it)
            and reaches the contact ends that the smoothing window blurs. The residual it bounds
            is systematic (drag, capture jitter: 3-4 mm on the shipped arcs), not white noise.
        dtype: of the returned tensors.

    Raises:
        DataFormatError: malformed file, naming the file and the line.
    """
    if not isinstance(path, str | os.PathLike):
        raise TypeError(f"path: expected a file path (str or os.PathLike), got "
                        f"{type(path).__name__} {path!r}")
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"path: no file at {str(path)!r}")
    max_gap = check_int(max_gap, "max_gap", minimum=0)
    min_duration = check_positive(min_duration, "min_duration", allow_zero=True)
    gravity = check_positive(gravity, "gravity")
    accel_tol = check_positive(accel_tol, "accel_tol")
    window = check_positive(window, "window")
    fit_tol = check_positive(fit_tol, "fit_tol")
    if dtype is not None and not (isinstance(dtype, torch.dtype) and dtype.is_floating_point):
        raise TypeError(f"dtype: expected a floating torch.dtype, got {dtype!r}")
    try:
        lines = path.read_text().splitlines()
    except UnicodeDecodeError as exc:
        raise DataFormatError(f"{path}:1: not a text file ({exc})") from None
    if not lines:
        raise DataFormatError(f"{path}:1: empty file")
    if units is not None and units not in _UNITS:
        raise ValueError(f"units: expected one of {sorted(_UNITS)}, got {units!r}")
    if lines[0].startswith("NO_OF_FRAMES") or "\t" in lines[0]:
        _, t, pos = _read_qualisys(path, lines, marker)
        pos = pos * _UNITS[units or "mm"]
        segments = [(t, pos)]
        split_arcs = True if split_arcs is None else split_arcs
    else:
        ids, t, pos = _read_csv(path, lines)
        pos = pos * _UNITS[units or "m"]
        _, first, inverse = np.unique(ids, return_index=True, return_inverse=True)
        order = np.argsort(first)  # keep the file's throw order
        segments = [(t[inverse == j], pos[inverse == j]) for j in order]
    if split_arcs:
        arcs = []
        for tt, pp in segments:
            for a in _cut_arcs(tt, pp, max_gap, min_duration, gravity, accel_tol,
                                    window, fit_tol):
                arcs.append((tt[a] - tt[a[0]], pp[a]))
        segments = arcs
        if not segments:
            raise DataFormatError(f"{path}: no free-flight arc of at least {min_duration} s found")
    try:
        return _pad(segments, dtype)
    except ValueError as exc:  # e.g. a throw's rows out of time order
        raise DataFormatError(f"{path}: {exc}") from None


def jugglebot_throws(dtype: torch.dtype | None = None) -> BallTrajectories:
    """The 56 real free-flight arcs shipped with torchmi (Jugglebot mocap, 300 Hz, MIT licence).

    Returns:
        BallTrajectories with ``t (56, T)`` from each arc's start, ``pos (56, T, 3)`` metres.
    """
    return load_throws(jugglebot_path("throws.csv"), dtype=dtype)


def jugglebot_path(name: str = "throws.csv") -> Path:
    """Path of a shipped Jugglebot file (``throws.csv`` or the raw Qualisys ``.tsv``)."""
    return Path(str(resources.files("torchmi") / "data" / "jugglebot" / name))
