"""Benchmarks that print their numbers (never timed tests). One module per topic, each with ``run(args)``.

* :mod:`pcm_lite.bench.data` — scenarios generated per second, samples featurised per second.
* :mod:`pcm_lite.bench.latency` — inference latency of every model, ODE function evaluations, batched vs loop.
* :mod:`pcm_lite.bench.train` — training throughput (samples/s) for ``lite`` and ``paper``.
"""

#: benchmark name -> (module, one-line description)
BENCHMARKS: dict[str, tuple[str, str]] = {
    "data": ("pcm_lite.bench.data", "scenarios generated / samples featurised per second"),
    "latency": ("pcm_lite.bench.latency", "latency at batch 1, ODE evaluations, batched vs loop"),
    "train": ("pcm_lite.bench.train", "training throughput (samples/s) for lite and paper"),
}
