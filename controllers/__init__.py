"""Decision laws behind the :class:`cavenv.controller.Controller` interface: the nominal
controller, the paper's collaborative FTC and the baselines."""
from pathlib import Path

import cavenv
from cavenv.numba_cache import drop_stale_caches

# before any kernel loads: this package's kernels call cavenv's, so their caches go when a source of either
# changed (cavenv.numba_cache; cavenv's own caches are its own import's business)
drop_stale_caches(Path(__file__).resolve().parent, depends_on=(Path(cavenv.__file__).resolve().parent,))

from .cbf_qp import CBFSafetyFilter as CBFSafetyFilter  # noqa: E402
