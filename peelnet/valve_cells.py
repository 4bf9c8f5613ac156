"""What valves add to a discretisation: the law with the leak floor for the cells and
faces of each span, their squeeze coefficients and the control node's slot (see
:mod:`peelnet.elements.valve` for the model). Called by :func:`peelnet.discretise.discretise`."""

from __future__ import annotations

import numpy as np

from .elements.valve import CLOSED_AT, OPENED_AT, _cell_average, footprint, valve_law

__all__ = ["apply_valves"]


def apply_valves(net, chans, cell_offset, z_all, w_all, laws, node_slot, fL, fR, flaw,
                 edge_faces, cell_law, cell_beta, cell_ctrl, face_beta, face_ctrl) -> list:
    """Set the valve couplings of a discretisation in place (see the module docstring).

    Appends one law per valve to ``laws`` and points the span's cells and faces at it
    (``fL``, ``fR``, ``flaw``, ``cell_*`` and ``face_*`` are arrays, set in place).
    Returns the valves' monitors (one dict per valve: its most squeezed cell, its law
    constants and closure thresholds), kept as ``System.valves``.
    """
    info = []
    for vname, v in net.valves.items():
        ch = v["channel"]
        c = chans.index(ch)
        L = net.edge(ch)["length"]
        o, e = int(cell_offset[c]), int(cell_offset[c + 1])
        f0, f1 = v["span"]
        lo = (z_all[o:e] - 0.5 * w_all[o:e]) / L
        hi = (z_all[o:e] + 0.5 * w_all[o:e]) / L
        chi_cell = _cell_average(f0, f1, lo, hi)
        law = valve_law(net, v)
        li = len(laws)
        laws.append(law)
        ctrl = node_slot[v["control"]]
        bcoef = v["coupling"] * law.alpha
        in_span = chi_cell > 0
        for k in np.flatnonzero(in_span):
            i = o + int(k)
            cell_law[i] = li
            cell_beta[i] = bcoef * chi_cell[k]
            cell_ctrl[i] = ctrl
        first, last = edge_faces[ch]
        for f in range(first, last + 1):
            # the face position from its neighbouring cells
            L_, R_ = fL[f], fR[f]
            left_cell = L_ if o <= L_ < e else None
            right_cell = R_ if o <= R_ < e else None
            if left_cell is not None:
                zf = (z_all[left_cell] + 0.5 * w_all[left_cell]) / L
            else:
                zf = (z_all[right_cell] - 0.5 * w_all[right_cell]) / L
            chi_f = float(footprint(zf, f0, f1))
            touches = chi_f > 0 or (left_cell is not None and in_span[left_cell - o]) or \
                (right_cell is not None and in_span[right_cell - o])
            if touches:
                flaw[f] = li
                face_beta[f] = bcoef * chi_f
                face_ctrl[f] = ctrl
        k_c = int(np.argmax(chi_cell))
        info.append(dict(name=vname, channel=ch, cell=o + k_c, local_cell=k_c,
                         chi=float(chi_cell[k_c]), beta=float(bcoef * chi_cell[k_c]),
                         ctrl=int(ctrl), law=li, threshold=float(law.Uc),
                         A0=law.A0, a=law.compliance, A_leak=law.Ul * law.pir2,
                         A_contact=law.Uc * law.pir2, coupling=v["coupling"],
                         control=v["control"], closed_at=CLOSED_AT, opened_at=OPENED_AT))
    return info
