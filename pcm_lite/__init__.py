"""pcm-lite: a laptop-scale, literate re-implementation of the Physics-guided Causal Model (PCM).

The package is the single source of the reference code that the course notebooks teach. One module per
idea of the paper; see ``README.md`` for the map from modules to notebooks.

Importing it sets ``OMP_WAIT_POLICY=PASSIVE`` (unless already set) before torch starts its thread pool: on a
busy 2-core laptop, OpenMP's default spin-waiting made 2-thread training steps 10-35x slower than 1 thread;
passive waiting costs little when the machine is idle. It only takes effect if torch is imported after
``pcm_lite``.
"""

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

__version__ = "0.1.0"
