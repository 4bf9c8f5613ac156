"""Network elements declared in one place each (see :mod:`peelnet.elements.base`).

:data:`EDGE_ELEMENTS` registers the edges that store nothing; adding one is a module
here, a line below, its law's branch in :mod:`peelnet.faces` when it has a new one, and
its ``Network.add_<kind>`` method. :data:`NODE_ELEMENTS` registers the free nodes with
parameters (the compliant chamber).
"""

from __future__ import annotations

from .chamber import Chamber
from .check_valve import CheckValve
from .manifold import Manifold

__all__ = ["EDGE_ELEMENTS", "NODE_ELEMENTS"]

#: edge kind -> its element (in the order scene files list them)
EDGE_ELEMENTS = {el.kind: el for el in (Manifold(), CheckValve())}

#: node kind -> its element, for the free nodes with parameters (junctions have none)
NODE_ELEMENTS = {el.kind: el for el in (Chamber(),)}
