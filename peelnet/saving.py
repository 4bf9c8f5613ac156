"""Event-aware saving: denser saved states around front arrivals and valve switching.

The default save grid (101 equal intervals) leaves a few points across a valve's
closing or a front's arrival in a long run. With event saves, the stepper also delivers
interpolated states on a grid ``refine`` times finer (interpolation costs no steps: the
step sequence and every other saved state are unchanged), and those within ``window``
coarse intervals of an event are kept as extra saved times; the others are dropped.

Events are known only after the step that found them, so a fine state waits until the
run has passed it by ``window`` (and the events of that stretch are in) before it is
kept or dropped: saved times still reach the recorder (and the HDF5 file) in order, a
little later. The stepper delivers each batch of outputs after the events found up to
the time it reached, so the states of a batch older than ``window`` can be decided at
once and only its last ``window`` has to wait (copied); below ``DEFER_BYTES`` of
waiting states they all wait, to be recorded in one call. At the end of the run, a stop or a failure,
everything waiting is decided with the events found so far.
"""

from __future__ import annotations

from collections import deque

import numpy as np

__all__ = ["fine_times", "is_member", "EventSaver", "EVENT_REFINE", "EVENT_WINDOW", "MAX_EXTRA"]

#: the fine grid is this many times finer than the save grid
EVENT_REFINE = 10
#: fine states within this many save intervals of an event are kept
EVENT_WINDOW = 2.0
#: at most this many extra saves per save of the grid (a chattering valve would
#: otherwise keep the whole fine grid)
MAX_EXTRA = 2
#: decided states are recorded at once only when the waiting ones (pressures and
#: volumes) hold this many bytes; below it they wait with the rest, so a small run
#: records its states in one call (each costs a snapshot and an append, ~50 us)
DEFER_BYTES = 1 << 20


def fine_times(save, refine=EVENT_REFINE) -> np.ndarray:
    """``refine - 1`` equally spaced times strictly inside each interval of ``save``."""
    save = np.asarray(save, float)
    if refine <= 1 or save.size < 2:
        return np.zeros(0)
    frac = np.arange(1, int(refine)) / int(refine)
    return (save[:-1, None] + np.diff(save)[:, None] * frac[None, :]).ravel()


def is_member(sorted_values, T) -> np.ndarray:
    """Which entries of ``T`` occur exactly in the sorted array ``sorted_values``."""
    T = np.asarray(T, float)
    if not sorted_values.size:
        return np.zeros(T.shape, bool)
    if T.size <= 4 and T.ndim == 1:           # (a final state: a set lookup, no numpy)
        vals = set(sorted_values.tolist()) if sorted_values.size <= 64 else None
        if vals is not None:
            return np.array([t in vals for t in T.tolist()], dtype=bool)
    k = np.minimum(np.searchsorted(sorted_values, T), sorted_values.size - 1)
    return sorted_values[k] == T


class EventSaver:
    """Sits between the stepper's outputs and the recorder; works on batches of rows.

    Parameters
    ----------
    stepper : Stepper
        Asked for its reached time (``.t``) and its events (``.events()``).
    record : callable
        ``record(T, Y, V, B, series)`` saves the states of rows ``T`` (arrays with a
        leading row axis; ``series`` maps names to such arrays).
    save, fine : arrays
        The save grid (always kept) and the fine times (kept near events).
    window : float
        Half-width (s) of the neighbourhood of an event in which fine states are kept.
    max_extra : int
        Most fine states kept in all.
    """

    def __init__(self, stepper, record, save, fine, window, max_extra):
        self.stp = stepper
        self.record = record
        self.save = np.unique(np.asarray(save, float))
        self.fine = np.unique(np.asarray(fine, float))
        self.window = float(window)
        self.left = int(max_extra)
        self.pending = []          # batches waiting: (T, is_save, Y, V, B, series)
        self.last = -np.inf        # latest time taken (a batch delivered again is skipped)
        self.ev = np.zeros(0)
        self.kept = 0

    def wants(self, T) -> np.ndarray:
        """Which of the times ``T`` are saves or fine times."""
        return is_member(self.save, T) | is_member(self.fine, T)

    def on_outputs(self, T, Y, V, B, series):
        """Interpolated states at the times ``T`` (saves or fine times, increasing; the
        arrays may be the stepper's buffer: what has to wait is copied). The stepper has
        delivered its events up to the time it reached (``.t``) before this batch."""
        known = self.stp.t
        self.ev = np.sort(np.asarray(self.stp.events().time, float))
        new = np.asarray(T, float) > self.last
        if np.any(new):
            if not np.all(new):
                T, Y, V, B = T[new], Y[new], V[new], B[new]
                series = {k: v[new] for k, v in series.items()}
            self.pending.append((T, is_member(self.save, T), Y, V, B, series))
            self.last = float(T[-1])
        self._flush(known)

    def finish(self):
        """Decide every waiting state with the events found so far (end of a run)."""
        self.ev = np.sort(np.asarray(self.stp.events().time, float))
        self._flush(np.inf)

    def _near_event(self, T) -> np.ndarray:
        T = np.asarray(T, float)
        if not self.ev.size:
            return np.zeros(T.shape, bool)
        k = np.searchsorted(self.ev, T)
        before = np.abs(self.ev[np.clip(k - 1, 0, self.ev.size - 1)] - T)
        after = np.abs(self.ev[np.clip(k, 0, self.ev.size - 1)] - T)
        return np.minimum(before, after) <= self.window

    def _flush(self, known):
        if not self.pending:
            return
        if len(self.pending) == 1:
            T, is_save, Y, V, B, series = self.pending[0]
        else:
            T, is_save, Y, V, B = (np.concatenate([b[i] for b in self.pending])
                                   for i in range(5))
            series = {k: np.concatenate([b[5][k] for b in self.pending])
                      for k in self.pending[0][5]}
        # times increase, so the decided states are a prefix
        n = T.size if known == np.inf else int(np.searchsorted(T + self.window, known,
                                                               side="right"))
        if n < T.size and Y.nbytes + V.nbytes < DEFER_BYTES:
            n = 0       # a short stretch waits whole: one record (snapshot, append) for it
        extra = ~is_save[:n] & self._near_event(T[:n])
        cand = np.flatnonzero(extra)
        extra[cand[self.left:]] = False      # the budget goes to the earliest
        take = is_save[:n] | extra
        self.left -= int(min(cand.size, self.left))
        self.kept += int(np.count_nonzero(extra))
        if np.any(take):
            self.record(T[:n][take], Y[:n][take], V[:n][take], B[:n][take],
                        {k: v[:n][take] for k, v in series.items()})
        # what waits is copied (the arrays may be the stepper's reused buffer)
        self.pending = [] if n == T.size else \
            [(T[n:].copy(), is_save[n:].copy(), np.array(Y[n:]), np.array(V[n:]),
              np.array(B[n:]), {k: np.array(v[n:]) for k, v in series.items()})]
