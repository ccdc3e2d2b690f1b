"""A worker preload for Scenario input: :mod:`rasterkit._preload`, plus the compiled
Scenario decoder (:func:`rasterkit.womd.scenario.warm_up`, loaded from numba's disk
cache: 0.1-0.3 s measured, see docs/performance.md).

Not the default preload: a conversion loads the decoder lazily, in each worker on its
first Scenario record, so tf.Example conversions never pay for it and a Scenario
conversion pays it once per worker process (in parallel, like the preload would). Give
it where every task's time should be the steady state, e.g.
``ProcessExecutor(1, preload=("rasterkit._preload_scenario",))`` (benchmarks/convert.py).
"""

import rasterkit._preload  # noqa: F401
from rasterkit.womd.scenario import warm_up

warm_up()
