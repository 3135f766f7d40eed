"""Safe reading and writing of ScenarioNet databases (``dataset_summary.pkl``, ``dataset_mapping.pkl``, ``sd_*.pkl``).

Introduced in ``notebooks/01_scenarios.ipynb``. (The reader, restricted unpickler and canonicalisation are
added on top of this writer.)
"""

from __future__ import annotations

import os
import pickle
from collections.abc import Iterable
from pathlib import Path

SUMMARY_FILE = "dataset_summary.pkl"
MAPPING_FILE = "dataset_mapping.pkl"


def export_file_name(dataset: str, version: str, scenario_id: str) -> str:
    """``ScenarioDescription.get_export_file_name``: ``sd_{dataset}_{version}_{scenario_id}.pkl``."""
    return f"sd_{dataset}_{version}_{scenario_id}.pkl"


def write_dataset(folder: str | os.PathLike, scenarios: Iterable[dict]) -> list[str]:
    """Write scenario dicts as a ScenarioNet database; return the file names written.

    Each scenario is a plain dict (``id``, ``version``, ``length``, ``tracks``, ``dynamic_map_states``,
    ``map_features``, ``metadata``) of numpy arrays and builtins, as ``ScenarioDescription.to_dict()`` gives.
    Writes ``sd_<dataset>_<version>_<id>.pkl`` per scenario (pickle protocol 4), ``dataset_summary.pkl``
    (file name -> metadata) and ``dataset_mapping.pkl`` (file name -> ``''``).
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    summary: dict[str, dict] = {}
    for sc in scenarios:
        md = sc["metadata"]
        name = export_file_name(md["dataset"], sc["version"], sc["id"])
        with open(folder / name, "wb") as f:
            pickle.dump(sc, f, protocol=4)
        summary[name] = md
    with open(folder / SUMMARY_FILE, "wb") as f:
        pickle.dump(summary, f, protocol=4)
    with open(folder / MAPPING_FILE, "wb") as f:
        pickle.dump({name: "" for name in summary}, f, protocol=4)
    return list(summary)
