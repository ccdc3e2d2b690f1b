"""Imported once by the local executor's forkserver, before it forks the workers.

It imports the conversion code and loads the compiled drawing kernels (from numba's
disk cache, or compiled the first time; docs/performance.md has the costs), so every
worker process inherits them ready to run instead of paying that on its first shard.
"""

import rasterkit.convert  # noqa: F401
from rasterkit.layers.draw import warm_up

warm_up()
