"""The paper's experiments at laptop scale: plans, data, shared training runs, the zero-shot protocol and
its statistics (the orchestration of ``pcm-lite reproduce`` is :mod:`pcm_lite.experiments.reproduce`).



**Zero-shot protocol** (paper Section IV, Tables I-II): train on the *source dataset* only (its validation
split is carved out of its own training scenarios), then evaluate on the test set of every *target dataset*
and on the source's own test set (the in-domain reference). The datasets are the styles of
:mod:`pcm_lite.data.synthetic.domains`: each mixes the same four city layouts and the targets shift one factor
each (map conventions, recording, driving culture, a spurious map feature) or all of them, as real datasets
differ. Methods: PCM-lite, Wayformer-lite (PCM with both components off), constant velocity and CTRV
(deterministic: one evaluation, std 0). Learned methods run once per seed; a table cell is the mean ± sample
standard deviation (ddof = 1) over seeds; "unseen" columns average the targets with equal weight.

**Extrapolation stress test** (secondary): the earlier protocol, trained on one city (``gridtown``: straight
roads, right-angle junctions) and tested on the other cities, whose curves it never saw. It tests
extrapolation to unseen manoeuvres, not a dataset shift; :attr:`Plan.extrapolation_seeds` sets its runs.

**Sharing.** A trained model is identified by its resolved config (training seed included) and its training
data; runs are cached in ``<out>/runs/<variant>_<hash>_s<seed>/``. PCM at k = 0.5, lambda = 1 is the zero-shot
PCM, the ablation's full model and a point of both sweeps; Wayformer-lite is the ablation's "neither" row. For
variants without the disentangled encoder, k and lambda do not enter the model and are normalised out of the
hash. An interrupted ``reproduce`` picks up finished runs and resumes unfinished ones from ``last.pt``.
"""

from __future__ import annotations

import dataclasses
import shutil
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from pcm_lite import paths
from pcm_lite.config import Config, get_config
from pcm_lite.data.shards import is_cache
from pcm_lite.data.synthetic import make_dataset, make_styled_dataset
from pcm_lite.data.synthetic.cities import CITIES
from pcm_lite.data.synthetic.domains import DATASET_VERSION, DATASETS, SOURCE, TARGETS

#: table row name -> model variant (:data:`pcm_lite.model.pcm.MODEL_VARIANTS`) for learned methods
LEARNED: dict[str, str] = {"PCM-lite": "pcm", "Wayformer-lite": "wayformer"}
#: table row name -> baseline name (:data:`pcm_lite.evaluation.evaluate.BASELINES`)
PHYSICS: dict[str, str] = {"Constant velocity": "cv", "CTRV": "ctrv"}
#: Table III rows: (disentangled encoder, CausalODE decoder, variant)
ABLATION_ROWS: tuple[tuple[bool, bool, str], ...] = (
    (False, False, "wayformer"),
    (False, True, "pcm_no_dis"),
    (True, False, "pcm_no_ode"),
    (True, True, "pcm"),
)


# ----------------------------------------------------------------------------------------------------------
# the plan: how big a reproduction is
# ----------------------------------------------------------------------------------------------------------
@dataclass
class Plan:
    """Everything that sets the scale of a reproduction (see :func:`quick_plan`, :func:`full_plan`).

    ``data``: ``"sample"`` uses the bundled ``data/sample/<city>/{train,test}``; ``"generate"`` makes
    ``n_train`` / ``n_test`` scenarios per city with :func:`pcm_lite.data.synthetic.make_dataset`, cached
    under
    :func:`pcm_lite.paths.cache_dir` (never committed).
    """

    name: str = "quick"
    seeds: list[int] = field(default_factory=lambda: [0])
    ablation_seeds: list[int] = field(default_factory=lambda: [0])
    sweep_seeds: list[int] = field(default_factory=lambda: [0])
    k_values: list[float] = field(default_factory=lambda: [0.2, 0.5, 0.8])
    lambda_values: list[float] = field(default_factory=lambda: [0.0, 0.5, 1.0])
    epochs: int = 4
    max_steps: int | None = None
    source: str | None = None  #: None -> the first preset of pcm_lite.data.synthetic.CITIES that has data
    cities: list[str] | None = None  #: None -> every city found
    #: the extrapolation test's city data: "sample", "generate" or "folders" (then ``folders`` names them)
    data: str = "sample"
    folders: dict | None = None  #: {city or dataset: {"train": folder, "test": folder}} for data="folders"
    n_train: int = 0
    n_test: int = 0
    data_seed: int = 1000  #: generator seed of the train split; the test splits use data_seed + test_offset
    #: which test scenes the zero-shot protocol reads: 1 = the development test sets (data_seed + 1, on which
    #: designs were compared and that the notebooks show), 2 = the final test sets (data_seed + 2), which only
    #: the full ``pcm-lite reproduce`` and the shipped models' records read
    test_offset: int = 1
    preset: str = "lite"
    model_overrides: dict = field(default_factory=dict)
    feature_overrides: dict = field(default_factory=dict)
    train_overrides: dict = field(default_factory=dict)
    #: the zero-shot protocol: scenarios of the source dataset's train split and of every test split
    n_dataset_train: int = 40
    n_dataset_test: int = 12
    targets: list[str] | None = None  #: target dataset styles (None: all of domains.TARGETS)
    extrapolation_seeds: list[int] = field(default_factory=lambda: [0])  #: [] skips the stress test
    latency_repeats: int = 20
    latency_paper: bool = True  #: also time PCM / Wayformer at the paper's sizes
    figure_scenes: int = 4
    threads: int | None = None

    def base_config(self) -> Config:
        """The preset with this plan's overrides (epochs included)."""
        cfg = get_config(self.preset)
        cfg = dataclasses.replace(
            cfg,
            features=dataclasses.replace(cfg.features, **self.feature_overrides),
            model=dataclasses.replace(cfg.model, **self.model_overrides),
            train=dataclasses.replace(cfg.train, epochs=self.epochs, **self.train_overrides),
        )
        return cfg

    def label(self) -> str:
        """A one-line description for tables and the summary."""
        data = (f"datasets {self.n_dataset_train} train / {self.n_dataset_test} test scenarios; "
                "extrapolation: ")
        data += {"sample": "bundled data/sample",
                "generate": f"generated, {self.n_train} train / {self.n_test} test scenarios per city",
                "folders": f"folders {sorted(self.folders or {})}"}.get(self.data, self.data)
        steps = f" (max {self.max_steps} steps)" if self.max_steps else ""
        return (f"{self.name}: preset {self.preset}, {self.epochs} epochs{steps}, seeds {self.seeds}, "
                f"data {data}")


def quick_plan() -> Plan:
    """``reproduce --quick``: a smoke run (a few minutes on 2 cores) on small generated datasets (40 source
    training scenarios, 12 test scenarios per dataset) and the bundled cities, 1 seed, 3 sweep points each.
    Labelled quick."""
    return Plan(name="quick")


def full_plan() -> Plan:
    """``reproduce`` (about 1 h 45 min on 2 cores; ``--skip k`` about 1.5 h): 400 generated source-dataset
    scenarios (3,681 samples) and the final test sets (40 scenarios per dataset, generator seed 1002), at most
    30 epochs with early stopping (patience 4), 3 seeds for the zero-shot tables and the ablation, the k grid
    and a log-scale lambda grid (1 seed), and the one-city extrapolation test (1 seed). 23 distinct training
    runs.

    Measured on 2 cores (load ~2): ``--skip k --real`` (19 runs, 2 at a time, then the extrapolation test and
    the real-data tables) took 89 min, 69 of them training and evaluation (about 7-8 min per run)."""
    return Plan(
        name="full",
        seeds=[0, 1, 2],
        ablation_seeds=[0, 1, 2],
        sweep_seeds=[0],
        k_values=[0.2, 0.4, 0.5, 0.6, 0.8],
        lambda_values=[0.0, 0.01, 0.1, 1.0, 10.0, 100.0],
        epochs=30,
        train_overrides={"patience": 4},
        test_offset=2,
        data="generate",
        n_train=400,
        n_test=30,
        n_dataset_train=400,
        n_dataset_test=40,
        extrapolation_seeds=[0],
        latency_repeats=50,
        figure_scenes=6,
    )


def tiny_plan() -> Plan:
    """For tests and smoke runs: 3 scenarios per city, d = 16, 1 layer, 2 steps. Numbers are meaningless."""
    return Plan(
        name="tiny",
        seeds=[0, 1],
        ablation_seeds=[0],
        sweep_seeds=[0],
        k_values=[0.2, 0.5],
        lambda_values=[0.0, 1.0],
        epochs=1,
        max_steps=2,
        data="generate",
        n_train=3,
        n_test=2,
        n_dataset_train=4,
        n_dataset_test=2,
        targets=["recording", "all"],
        data_seed=7,
        model_overrides=dict(
            d=16, num_heads=2, num_latents=4, enc_self_layers=1, dec_layers=1, ode_hidden=16, ode_layers=2
        ),
        feature_overrides=dict(max_agents=4, max_polylines=8, polyline_points=4),
        train_overrides=dict(batch_size=8, val_fraction=0.34),
        latency_repeats=2,
        latency_paper=False,
        figure_scenes=2,
    )


PLANS = {"quick": quick_plan, "full": full_plan, "tiny": tiny_plan}


# ----------------------------------------------------------------------------------------------------------
# data
# ----------------------------------------------------------------------------------------------------------
def _has_db(folder: Path) -> bool:
    """A ScenarioNet database (its summary) or a ``pcm-lite preprocess`` cache folder."""
    return (folder / "dataset_summary.pkl").is_file() or is_cache(folder)


def prepare_data(plan: Plan, workdir: Path | None = None) -> dict[str, dict[str, Path]]:
    """``{city: {'train': folder, 'test': folder}}`` for the plan (generating and caching when asked).
    """

    if plan.data == "sample":
        root = paths.sample_dir()
        found = (
            sorted(p.name for p in root.iterdir() if _has_db(p / "train") and _has_db(p / "test"))
            if root.is_dir()
            else []
        )
        cities = plan.cities or _preset_order(found)
        missing = [c for c in cities if c not in found]
        if missing or not cities:
            raise FileNotFoundError(
                f"{root}: no train/test ScenarioNet databases for {missing or 'any city'}; "
                "create them with `pcm-lite make-data` or use a plan with data='generate'"
            )
        return {c: {"train": root / c / "train", "test": root / c / "test"} for c in cities}
    if plan.data == "folders":
        if not plan.folders:
            raise ValueError("Plan.data = 'folders' needs Plan.folders = {name: {'train': ..., 'test': ...}}")
        out = {}
        for name, d in plan.folders.items():
            for split in ("train", "test"):
                if not _has_db(Path(d[split])):
                    raise FileNotFoundError(f"{d[split]}: not a ScenarioNet database ({name} {split}: no "
                                            "dataset_summary.pkl) nor a pcm-lite preprocess cache")
            out[name] = {"train": Path(d["train"]), "test": Path(d["test"])}
        return out
    if plan.data != "generate":
        raise ValueError(f"Plan.data must be 'sample', 'generate' or 'folders', got {plan.data!r}")

    cities = plan.cities or list(CITIES)
    source = plan.source or cities[0]
    base = Path(workdir) if workdir is not None else paths.cache_dir() / "reproduce_data"
    out: dict[str, dict[str, Path]] = {}
    for c in cities:
        # only the source city is trained on: the others need only a test split
        splits = [("test", plan.n_test, plan.data_seed + 1)]
        if c == source:
            splits.insert(0, ("train", plan.n_train, plan.data_seed))
        out[c] = {}
        for split, n, seed in splits:  # disjoint seeds: no test scene is a train scene
            db = base / f"{c}_{split}_n{n}_seed{seed}"
            if not _has_db(db):
                if db.exists():
                    shutil.rmtree(db)
                make_dataset(db, c, n, seed, split=split)
            out[c][split] = db
    return out


def prepare_datasets(plan: Plan, workdir: Path | None = None, jobs: int = 1,
                     train: bool = True) -> dict[str, dict[str, Path]]:
    """``{dataset: {'train': folder, 'test': folder}}`` of the zero-shot protocol, generated and cached.

    The source dataset gets a train split (``plan.n_dataset_train`` scenarios, seed ``plan.data_seed``) and
    a test split; every target gets a test split only (``plan.n_dataset_test`` scenarios, seed
    ``data_seed + plan.test_offset``: disjoint from training; see :attr:`Plan.test_offset`). ``train=False``:
    test splits only. Folders live under
    ``workdir`` or :func:`pcm_lite.paths.cache_dir`.
    """
    targets = list(plan.targets) if plan.targets is not None else list(TARGETS)
    unknown = [t for t in targets if t not in DATASETS or t == SOURCE.name]
    if unknown:
        raise ValueError(f"Plan.targets: unknown target dataset(s) {unknown}; choose from {list(TARGETS)}")
    base = Path(workdir) if workdir is not None else paths.cache_dir() / "reproduce_data"
    out: dict[str, dict[str, Path]] = {}
    for name in [SOURCE.name, *targets]:
        if plan.test_offset not in (1, 2):
            raise ValueError(f"Plan.test_offset must be 1 (development tests) or 2 (final tests), "
                             f"got {plan.test_offset!r}")
        splits = [("test", plan.n_dataset_test, plan.data_seed + plan.test_offset)]
        if name == SOURCE.name and train:
            splits.insert(0, ("train", plan.n_dataset_train, plan.data_seed))
        out[name] = {}
        for split, n, seed in splits:
            db = base / f"dataset-{name}_{split}_n{n}_seed{seed}_v{DATASET_VERSION}"
            if not _has_db(db):
                if db.exists():
                    shutil.rmtree(db)
                make_styled_dataset(db, name, n, seed, split=split, jobs=jobs)
            out[name][split] = db
    return out


def course_data(source: str | None = None) -> tuple[dict[str, dict[str, Path]], str, str]:
    """The notebooks' data: ``(data, source, origin)``.

    ``data`` is :func:`prepare_data` of the bundled ``data/sample``, or, in a copy without it, of small
    generated cities (12 train / 6 test scenarios, cached under :func:`pcm_lite.paths.cache_dir`).
    ``source`` is the given city or the first one. ``origin`` says in words which of the two it is.
    A source city without data raises ``ValueError`` naming the cities there are.
    """
    try:
        data, origin = prepare_data(Plan(data="sample")), "the bundled data/sample"
    except FileNotFoundError:  # no bundled sample
        data = prepare_data(Plan(data="generate", n_train=12, n_test=6, source=source or None))
        origin = "small generated databases (no data/sample in this copy)"
    source = source or next(iter(data))
    if source not in data:
        raise ValueError(f"SOURCE = {source!r} has no data; cities: {sorted(data)}")
    return data, source, origin


def _preset_order(names: Sequence[str]) -> list[str]:
    """City names in the order of the presets (the tables' column order), unknown names last."""
    order = [c for c in CITIES if c in names]
    return order + sorted(set(names) - set(order))
