"""Does the intervention do what it is for? The spurious-feature test and the latent probes of ``reproduce``.

* :func:`spurious_rows` -- the spurious-feature test. In the source every stop approach, and nothing else,
  carries the marking (the map's only stop cue); in the ``spurious`` target it lies on random approaches.
  For every method: its spurious / source minFDE6 ratio (CV's ratio says how much harder the target is by
  itself), how far its predictions move when the marking is removed from the same scenes (on the source,
  where the marking means "stop"; :func:`pcm_lite.evaluation.probes.marking_reliance`), and the
  spurious-target minFDE6 difference of PCM-lite to PCM without the intervention (``pcm_no_dis``), with a 95 %
  interval from resampling scenes.
* :func:`latent_rows` -- for every trained PCM variant (and each point of the lambda sweep): how far its
  predictions move when Z_M^- is redrawn, as do(Z_M^-) does, against when Z_M^+ is (see
  :func:`pcm_lite.evaluation.probes.latent_sensitivity`), and L_do / GMM in the last epoch.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from pcm_lite.config import Config
from pcm_lite.data.dataset import make_loader, scene_key
from pcm_lite.data.shards import open_dataset
from pcm_lite.evaluation.evaluate import evaluate
from pcm_lite.evaluation.probes import latent_sensitivity, marking_reliance
from pcm_lite.experiments.tables import mean_std, scene_bootstrap
from pcm_lite.model.checkpoint import load_checkpoint

SPURIOUS, SOURCE_NAME = "spurious", "source"


def _models(reg, keys: dict[int, str]) -> list:
    """The best.pt models of a method's runs, in seed order."""
    return [load_checkpoint(Path(reg.get(k)["run_dir"]) / "best.pt") for _, k in sorted(keys.items())]


def spurious_rows(reg, methods: dict[str, dict[int, str]], baselines: dict[str, object],
                  tests: dict[str, Path], cfg: Config,
                  reference: tuple[str, str] = ("PCM-lite", "PCM w/o disentangle")) -> tuple[list[dict], str]:
    """Rows ``{method, ratio, cv_ratio_x, shift_m2, fde_with, fde_without, n_marked}`` and a one-line verdict.

    ``methods``: ``{row name: {seed: run key}}`` of trained models; ``baselines``: ``{row name: predictor}``.
    ``tests`` must hold the ``source`` and ``spurious`` test folders.
    """
    if SPURIOUS not in tests or SOURCE_NAME not in tests:
        return [], ""
    data = {d: open_dataset([tests[d]], cfg.features, verbose=False) for d in (SOURCE_NAME, SPURIOUS)}
    loaders = {d: make_loader(ds, batch_size=64) for d, ds in data.items()}
    preds = {name: [(m, c) for m, c, _ in _models(reg, keys)] for name, keys in methods.items()}
    preds.update({name: [(p, cfg)] for name, p in baselines.items()})
    per: dict[str, dict[str, np.ndarray]] = {}
    rows, scenes = [], []
    for name, models in preds.items():
        fde = {d: [] for d in data}
        rel = []
        for model, mcfg in models:
            for d, ds in data.items():
                res = evaluate(model, None, mcfg, dataset=ds)
                fde[d].append(np.asarray(res["per_sample"]["minFDE6"]))
                if d == SPURIOUS and not scenes:  # the same samples, in the same order, for every method
                    scenes = [scene_key(m) for m in res["meta"]]
            rel.append(marking_reliance(model, loaders[SOURCE_NAME]))
        per[name] = {d: np.nanmean(np.stack(v), axis=0) for d, v in fde.items()}
        ratios = [float(np.nanmean(a) / np.nanmean(b)) for a, b in zip(fde[SPURIOUS], fde[SOURCE_NAME])]
        rows.append({"method": name, "ratio": mean_std(ratios) if len(ratios) > 1 else ratios[0],
                     "shift_m2": mean_std([r["shift"] for r in rel]),
                     "fde_with": mean_std([r["minFDE6"] for r in rel]),
                     "fde_without": mean_std([r["minFDE6_without"] for r in rel]),
                     "n_marked": rel[0]["n"]})
    cv = next((r for r in rows if r["method"] == "Constant velocity"), None)
    for r in rows:
        base = cv["ratio"] if cv else math.nan
        a = r["ratio"][0] if isinstance(r["ratio"], tuple) else r["ratio"]
        b = base[0] if isinstance(base, tuple) else base
        r["cv_ratio_x"] = a / b if b and math.isfinite(b) else math.nan
    verdict = ""
    a, b = reference
    if a in per and b in per:
        d, lo, hi = scene_bootstrap(per[a][SPURIOUS] - per[b][SPURIOUS], scenes)
        word = ("the intervention helps" if hi < 0 else "the intervention hurts" if lo > 0
                else "no difference that this test can resolve")
        verdict = (f"On the spurious target, {a} minus {b} (minFDE6, per sample, mean over seeds): "
                   f"{d:+.3f} m, 95 % interval [{lo:+.3f}, {hi:+.3f}] from resampling the "
                   f"{len(set(scenes))} scenes ({word}).")
    return rows, verdict


SPURIOUS_COLUMNS = [
    ("method", "Method"), ("ratio", "spurious / source minFDE6"), ("cv_ratio_x", "ratio / CV's ratio"),
    ("n_marked", "source samples with a marking"), ("shift_m2", "prediction shift without the marking (m²)"),
    ("fde_with", "minFDE6 with the marking"), ("fde_without", "minFDE6 without it"),
]


def latent_rows(reg, variants: dict[str, dict[int, str]], test: Path, cfg: Config) -> list[dict]:
    """Rows ``{run, z_minus, z_plus, ratio, l_do_over_gmm}`` for every run of ``variants``
    (``{row name: {seed: run key}}``), on the ``test`` folder."""
    rows = []
    ds = None
    for name, keys in variants.items():
        for seed, key in sorted(keys.items()):
            model, mcfg, ck = load_checkpoint(Path(reg.get(key)["run_dir"]) / "best.pt")
            if ds is None or mcfg.features != cfg.features:
                ds, cfg = open_dataset([test], mcfg.features, verbose=False), mcfg
            s = latent_sensitivity(model, make_loader(ds, batch_size=64), draws=2, seed=seed)
            hist = reg.get(key).get("history") or []
            last = next((h for h in reversed(hist) if h.get("train_gmm")), {})
            has = last.get("train_l_do") is not None
            ratio = last["train_l_do"] / abs(last["train_gmm"]) if has else None
            rows.append({"run": f"{name}, seed {seed}", "z_minus": s["z_minus"], "z_plus": s["z_plus"],
                         "ratio": s["z_minus"] / s["z_plus"] if s["z_plus"] > 0 else math.nan,
                         "l_do_over_gmm": ratio if ratio is not None else math.nan})
    return rows


LATENT_COLUMNS = [
    ("run", "run"), ("z_minus", "shift when Z_M^- is redrawn (m²)"),
    ("z_plus", "shift when Z_M^+ is redrawn (m²)"),
    ("ratio", "Z_M^- / Z_M^+"), ("l_do_over_gmm", "L_do / |GMM|, last epoch"),
]
