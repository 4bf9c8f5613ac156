"""How well the uniform mesh's front position is read off its cells: extrapolating
``p^3`` to zero through the last two wet cells (``res.front`` and the compiled front
monitor up to 8ba033a) against a volume-consistent estimate (theirs since), on the dry
full-law single channel of
``sundials_wp.py`` (front at 0.8 L, tight rtol 1e-8), errors against the similarity
solution's front, per cell count.

The volume estimate (``stepper._front_of``; here with scipy's root finder): near a
porous-medium front ``p = c d^(1/3)`` (``d`` the distance to the front; any law with
``K ~ p^3`` as ``p -> 0``). Take cell ``i``, two cells behind the last wet one (wet: above
``rel`` times the first cell's pressure), and the fluid beyond it, ``V = sum_{j > i} p_j
w_j`` (the stored area is linear in ``p`` on the open law); the exact cell average of
``c d^(1/3)`` over cell ``i`` and the integral beyond it give two equations for ``c`` and
the front ``s``: ``h(x) = x^(4/3) / ((x + 1)^(4/3) - x^(4/3)) = V / (p_i w_i)``, ``s = z_i +
w_i / 2 + x w_i``.

    OMP_NUM_THREADS=1 python benchmarks/front_estimate.py      # ~10 s

Writes ``benchmarks/results/front_estimate.json``.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
from scipy.optimize import brentq

sys.path.insert(0, str(Path(__file__).resolve().parent))

import peelnet as pn  # noqa: E402
from peelnet.reference import Similarity  # noqa: E402

from _common import CHANNEL, channel_case, footer, write  # noqa: E402

CELLS = [16, 32, 64, 128, 256, 512]
RELS = [0.03, 0.1, 0.3]


def p3_front(p, z, w, pwet, rel):
    """The rule ``res.front`` had up to 8ba033a: ``p^3`` extrapolated to zero through the
    last two wet cells."""
    wet = p > max(pwet, rel * p[0])
    k = int(np.argmin(wet)) if not wet.all() else p.size
    a = k - 1
    if a >= 1 and p[a - 1] > p[a]:
        va, vb = p[a] ** 3, p[a - 1] ** 3
        return float(z[a] + (z[a] - z[a - 1]) * va / (vb - va))
    return float(z[a] + 0.5 * w[a])


def volume_front(p, w, pwet, rel):
    """The volume-consistent front (m from the start) of one profile, or nan when there
    are fewer than three wet cells."""
    lo = np.concatenate([[0.0], np.cumsum(w)[:-1]])
    wet = p > max(pwet, rel * p[0])
    k = int(np.argmin(wet)) if not wet.all() else p.size
    i = k - 3
    if i < 0:
        return math.nan
    r = float(np.sum(np.maximum(p[i + 1:], 0.0) * w[i + 1:])) / (p[i] * w[i])
    h = lambda x: x ** (4 / 3) / ((x + 1) ** (4 / 3) - x ** (4 / 3)) - r  # noqa: E731
    x = brentq(h, 1e-14, 4.0 * (r + 1.0), xtol=1e-15)
    return float(lo[i] + w[i] + x * w[i])


def main():
    c = CHANNEL
    ref = Similarity(c["p0"], c["r"], c["a"], c["mu"])
    net, t_end = channel_case()
    zf, L = ref.front(t_end), c["L"]
    rows = []
    for n in CELLS:
        res = pn.simulate(net, t_end, cells=n, rtol=1e-8, save_at=[t_end])
        p, w = res.pressure("c")[-1], res.widths("c")
        z, pw = res.z("c"), res.meta["p_wet"]
        row = dict(cells=n, res_front=abs(float(res.front("c")[-1]) - zf) / L,
                   p3={str(rel): abs(p3_front(p, z, w, pw, rel) - zf) / L for rel in RELS},
                   volume={str(rel): abs(volume_front(p, w, pw, rel) - zf) / L
                           for rel in RELS})
        rows.append(row)
        print(f"{n:4d} cells: res.front {row['res_front']:.2e}, p^3 rule {row['p3']['0.03']:.2e}"
              ", volume estimate "
              + ", ".join(f"rel {k} {v:.2e}" for k, v in row["volume"].items()), flush=True)
    write("front_estimate", dict(case=dict(CHANNEL, t_end=t_end, z_f=zf), rtol=1e-8,
                                 command="python benchmarks/front_estimate.py", rows=rows))
    print(footer())


if __name__ == "__main__":
    main()
