"""pcm-lite: a laptop-scale, literate re-implementation of the Physics-guided Causal Model (PCM).

The package is the single source of the reference code that the course notebooks teach. One module per
idea of the paper; see ``README.md`` for the map from modules to notebooks.
"""

__version__ = "0.1.0"
