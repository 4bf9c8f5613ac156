"""Event-aware saving: denser saved states around front arrivals and valve switching.

The default save grid (101 equal intervals) leaves a few points across a valve's
closing or a front's arrival in a long run. With event saves, the stepper also delivers
interpolated states on a grid ``refine`` times finer (interpolation costs no steps: the
step sequence and every other saved state are unchanged), and those within ``window``
coarse intervals of an event are kept as extra saved times; the others are dropped.

Events are known only after the step that found them, so a fine state waits until the
run has passed it by ``window`` (and the events of that stretch are in) before it is
kept or dropped: saved times still reach the recorder (and the HDF5 file) in order, a
little later. At the end of the run, a stop or a failure, everything waiting is decided
with the events found so far.
"""

from __future__ import annotations

from collections import deque

import numpy as np

__all__ = ["fine_times", "EventSaver", "EVENT_REFINE", "EVENT_WINDOW", "MAX_EXTRA"]

#: the fine grid is this many times finer than the save grid
EVENT_REFINE = 10
#: fine states within this many save intervals of an event are kept
EVENT_WINDOW = 2.0
#: at most this many extra saves per save of the grid (a chattering valve would
#: otherwise keep the whole fine grid)
MAX_EXTRA = 2


def fine_times(save, refine=EVENT_REFINE) -> np.ndarray:
    """``refine - 1`` equally spaced times strictly inside each interval of ``save``."""
    save = np.asarray(save, float)
    if refine <= 1 or save.size < 2:
        return np.zeros(0)
    frac = np.arange(1, int(refine)) / int(refine)
    return (save[:-1, None] + np.diff(save)[:, None] * frac[None, :]).ravel()


class EventSaver:
    """Sits between the stepper's outputs and the recorder.

    Parameters
    ----------
    stepper : Stepper
        Asked for its reached time (``.t``) and its events (``.events()``).
    record : callable
        ``record(t, y, V, B, series)`` saves one state.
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
        self.save = set(np.asarray(save, float).tolist())
        self.fine = set(np.asarray(fine, float).tolist())
        self.window = float(window)
        self.left = int(max_extra)
        self.pending = deque()
        self.batch_end = None      # reached time during the current batch of outputs
        self.known = -np.inf       # events before this time are all known
        self.ev = np.zeros(0)
        self.kept = 0

    def wants(self, t) -> bool:
        return t in self.save or t in self.fine

    def on_output(self, t, y, V, B, series=None):
        """An interpolated state at ``t`` (a save or a fine time)."""
        reached = self.stp.t
        if reached != self.batch_end:
            # a new batch of outputs: the events of the previous batch have been read
            # (the stepper reads events after delivering a batch's outputs)
            if self.batch_end is not None:
                self.known = self.batch_end
            self.batch_end = reached
            self.ev = np.sort(np.asarray(self.stp.events().time, float))
        self.pending.append((t, t in self.save, np.array(y, float), np.array(V, float),
                             np.array(B, float), series))
        self._flush(self.known)

    def finish(self):
        """Decide every waiting state with the events found so far (end of a run)."""
        self.ev = np.sort(np.asarray(self.stp.events().time, float))
        self._flush(np.inf)

    def _near_event(self, t) -> bool:
        if not self.ev.size:
            return False
        k = int(np.searchsorted(self.ev, t))
        near = [abs(self.ev[i] - t) for i in (k - 1, k) if 0 <= i < self.ev.size]
        return min(near) <= self.window

    def _flush(self, known):
        while self.pending and (self.pending[0][0] + self.window <= known or known == np.inf):
            t, is_save, y, V, B, series = self.pending.popleft()
            if is_save:
                self.record(t, y, V, B, series)
            elif self.left > 0 and self._near_event(t):
                self.left -= 1
                self.kept += 1
                self.record(t, y, V, B, series)
