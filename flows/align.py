"""Old name of :mod:`consistentex.flows.sift_pairs` (kept so that existing imports work): "flow" alone names a
Prefect flow in this code base; the optical flows of pairs of views are "SIFT flows" or "pair flows"."""

import sys

from . import sift_pairs as _new

sys.modules[__name__] = _new
