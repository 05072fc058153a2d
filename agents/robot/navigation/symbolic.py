"""One lock for building CasADi functions.

CasADi's symbolic layer is not thread-safe: two controllers building a solver at once in two threads of one
process (robots solving or planning off the event loop: the Figure-5 runs, the in-process tier) crashed the
interpreter in ``mtimes``. Every symbolic build (NMPC NLP and RTI QP, trajectory optimisation) holds
``BUILD_LOCK``; evaluating built functions needs none.
"""

from __future__ import annotations

import threading

BUILD_LOCK = threading.RLock()
