"""The procedural multi-city scenario generator (synthetic ScenarioNet data for the zero-shot experiment).

``generate_scenario(city, seed, index)`` draws a street layout for the city preset (:mod:`.cities`), builds
the lane graph (:mod:`.roads`), simulates vehicles and cyclists with the kinematic bicycle model, pure
pursuit, IDM and right-of-way rules (:mod:`.drivers`) and pedestrians (:mod:`.agents`) for 2 s of warm-up
plus 8 s, and writes a raw ScenarioNet dict (:mod:`.writer`): T = 81 steps at dt = 0.1 s,
``current_time_index = 20``. The result is a pure function of ``(city, seed, index)``.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import zlib
from collections.abc import Iterable, Iterator

import numpy as np

from pcm_lite.data.scenarionet import write_dataset
from pcm_lite.data.synthetic.agents import Pedestrians
from pcm_lite.data.synthetic.cities import CITIES, CityPreset, get_city
from pcm_lite.data.synthetic.domains import (
    DATASETS,
    get_style,
    marking_lanes,
    marking_polygon,
    restyle_map,
    restyle_recording,
    styled_preset,
)
from pcm_lite.data.synthetic.drivers import simulate
from pcm_lite.data.synthetic.layout import LayoutError
from pcm_lite.data.synthetic.roads import build_network
from pcm_lite.data.synthetic.writer import DATASET, VERSION, write_scenario

__all__ = [
    "CITIES",
    "CityPreset",
    "generate_scenario",
    "generate_many",
    "iter_scenarios",
    "make_dataset",
    "make_styled_dataset",
    "DATASETS",
    "scenario_rng",
    "DATASET",
    "VERSION",
    "LENGTH",
    "CURRENT",
    "MAP_HALF",
]

LENGTH = 81  #: T: 20 past + current + 60 future steps
CURRENT = 20  #: ``current_time_index``
WARMUP = 12  #: simulated steps before the first recorded one (traffic settles)
MAP_HALF = 100.0  #: the written map and the valid region: the square |x|, |y| <= MAP_HALF (local frame)
SIM_MARGIN = 40.0  #: simulated beyond the written map, so that traffic flows in and out
MAX_ATTEMPTS = 25  #: layout / scene draws before giving up


def scenario_rng(city: str, seed: int, index: int, attempt: int = 0) -> np.random.Generator:
    """The generator's random stream for one scenario: a pure function of its arguments (no global state)."""
    return np.random.default_rng([zlib.crc32(city.encode()), int(seed), int(index), int(attempt)])


def generate_scenario(city: str, seed: int, index: int, style: str | None = None) -> dict:
    """Generate scenario ``index`` of ``city`` under ``seed`` as a raw ScenarioNet dict (deterministic).

    Draws again (``attempt`` 1, 2, ...) when a layout is unusable or no vehicle stays in view for the whole
    window, so every returned scenario has at least one entry in ``metadata["tracks_to_predict"]``.
    ``style`` names a dataset style of :data:`pcm_lite.data.synthetic.domains.DATASETS` (its driving
    culture, markings, map conventions and recording); ``None`` is the plain city, as before styles existed.
    Each style draws its own random stream, so its scenarios are not the source's with a few changes.
    """
    preset = get_city(city)
    st = get_style(style) if style is not None else None
    if st is not None:
        preset = styled_preset(preset, st)
    stream = city if st is None else f"{st.name}/{city}"
    last: Exception | None = None
    for attempt in range(MAX_ATTEMPTS):
        rng = scenario_rng(stream, seed, index, attempt)
        try:
            net = build_network(preset, rng, MAP_HALF + SIM_MARGIN, MAP_HALF)
            n_steps = WARMUP + LENGTH + 1
            peds = Pedestrians(net, preset, rng, n_steps * 0.1, MAP_HALF)
            sim = simulate(net, preset, rng, n_steps, peds)
            marks = []
            if st is not None:
                for li in marking_lanes(net.lanes, st, rng):
                    poly = marking_polygon(net.lanes[li].pts, net.lanes[li].width)
                    if poly is not None:
                        marks.append(poly)
            sc = write_scenario(net, sim, peds, city, seed, index, rng, WARMUP, LENGTH, CURRENT, MAP_HALF,
                                markings=marks, stop_signs=st is None or st.stop_signs)
            if st is not None:
                restyle_recording(restyle_map(sc, st, rng), st, rng)
                sc["metadata"]["style"] = st.name
                sid = f"{st.name}-{sc['id']}"
                sc["id"] = sc["metadata"]["scenario_id"] = sc["metadata"]["id"] = sid
        except (LayoutError, ValueError) as e:
            last = e
            continue
        sc["metadata"]["attempt"] = attempt
        return sc
    raise RuntimeError(f"{stream}/{seed}/{index}: no usable scenario in {MAX_ATTEMPTS} draws (last: {last})")


def iter_scenarios(city: str, n: int, seed: int) -> Iterator[dict]:
    """Yield scenarios ``0 .. n-1`` of ``city`` under ``seed``."""
    for i in range(n):
        yield generate_scenario(city, seed, i)


def _generate_task(task: tuple) -> dict:
    """One task of :func:`generate_many`: ``(city, seed, index)``, ``(city, seed, index, split)`` or
    ``(city, seed, index, split, style)``."""
    city, seed, index, *rest = task
    sc = generate_scenario(city, seed, index, style=rest[1] if len(rest) > 1 else None)
    if rest:
        sc["metadata"]["split"] = rest[0]
    return sc


def generate_many(tasks: Iterable[tuple], jobs: int = 1, chunksize: int = 4) -> Iterator[dict]:
    """Yield :func:`generate_scenario` for each ``(city, seed, index)`` task, in order.

    ``jobs > 1`` generates in that many worker processes (``fork`` where available: ``spawn`` re-imports
    ``__main__``, which fails for stdin scripts), but never more than there are tasks (as ``preprocess``
    caps its workers at its shards: ``--jobs 40`` for one scenario starts no pool at all), ``chunksize``
    tasks at a time (fewer when that leaves a worker idle); the scenarios are the same for any ``jobs`` (each
    is a pure function of its task). A task may carry a fourth item, the split name written to
    ``metadata["split"]`` (what :func:`make_dataset` passes).
    """
    tasks = [tuple(t) for t in tasks]
    jobs = min(int(jobs), len(tasks))
    if jobs > 1:
        method = "fork" if "fork" in mp.get_all_start_methods() else "spawn"
        chunksize = max(1, min(int(chunksize), len(tasks) // jobs))
        with mp.get_context(method).Pool(jobs) as pool:
            yield from pool.imap(_generate_task, tasks, chunksize=chunksize)
    else:
        yield from map(_generate_task, tasks)


def make_dataset(
    out: str | os.PathLike,
    city: str,
    n: int,
    seed: int,
    split: str = "train",
    progress: bool = False,
    jobs: int = 1,
    *,
    add: bool = False,
    overwrite: bool = False,
) -> list[str]:
    """Write ``n`` scenarios of ``city`` as a ScenarioNet database in ``out``; return the file names.

    ``split`` is recorded in each scenario's metadata (``metadata["split"]``); use disjoint seeds for train
    and test. ``progress`` shows a tqdm bar; ``jobs > 1`` generates in that many processes (same files:
    every scenario is a pure function of ``(city, seed, index)`` and the order is kept). ``add`` adds to the
    database already in ``out`` (refusing a file name it holds unless ``overwrite``): see
    :func:`pcm_lite.data.scenarionet.write_dataset`.
    """

    get_city(city)
    if n < 1:
        raise ValueError(f"make_dataset: n must be >= 1, got {n}")
    tasks = [(city, int(seed), i, split) for i in range(n)]
    return write_dataset(out, _progress(generate_many(tasks, jobs=jobs), n, city, split, progress), add=add,
                         overwrite=overwrite)


def make_styled_dataset(
    out: str | os.PathLike,
    style: str,
    n: int,
    seed: int,
    split: str = "train",
    progress: bool = False,
    jobs: int = 1,
    *,
    add: bool = False,
    overwrite: bool = False,
) -> list[str]:
    """Write ``n`` scenarios of the dataset style ``style`` (:data:`DATASETS`) as one ScenarioNet database.

    Scenario ``i`` comes from the style's city ``cities[i % len(cities)]`` with generator index ``i``, so
    every dataset mixes the same city layouts in the same proportions; the rest (``add``, ``overwrite``
    too) as :func:`make_dataset`.
    """
    st = get_style(style)
    if n < 1:
        raise ValueError(f"make_styled_dataset: n must be >= 1, got {n}")
    tasks = [(st.cities[i % len(st.cities)], int(seed), i, split, st.name) for i in range(n)]
    return write_dataset(out, _progress(generate_many(tasks, jobs=jobs), n, st.name, split, progress),
                         add=add, overwrite=overwrite)


def _progress(it, n: int, city: str, split: str, on: bool):
    if not on:
        return it
    from tqdm.auto import tqdm

    return tqdm(it, total=n, desc=f"{city}/{split}", unit="scn", leave=False)
