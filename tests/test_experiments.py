"""Tests of pcm_lite.experiments: plans, the zero-shot table builder, run sharing, a tiny reproduce."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pcm_lite.config import lite
from pcm_lite.evaluation.metrics import METRICS
from pcm_lite.experiments.runs import run_key, variant_config
from pcm_lite.experiments.tables import mean_std, relative_margin, summarize_method, zero_shot_tables


def fake_city(v: float) -> dict:
    """A city row whose four metrics derive from one number."""
    return {"minADE6": v / 2, "minFDE6": v, "brier_minFDE": v + 0.5, "miss_rate": min(1.0, v / 10)}


def fake_results() -> dict:
    """results[method][seed][city]: PCM better on unseen cities; the baseline is seed-independent."""
    pcm = {s: {"home": fake_city(1.0 + 0.1 * s), "a": fake_city(2.0 + 0.2 * s), "b": fake_city(3.0 + 0.2 * s)}
           for s in (0, 1, 2)}
    wf = {s: {"home": fake_city(0.9), "a": fake_city(3.0 + s), "b": fake_city(5.0 + s)} for s in (0, 1, 2)}
    cv = {s: {"home": fake_city(6.0), "a": fake_city(6.0), "b": fake_city(8.0)} for s in (0, 1, 2)}
    return {"PCM-lite": pcm, "Wayformer-lite": wf, "Constant velocity": cv}


def test_mean_std_uses_sample_std_and_ignores_nan():
    m, s = mean_std([1.0, 2.0, 3.0])
    assert m == pytest.approx(2.0) and s == pytest.approx(1.0)  # ddof = 1
    assert mean_std([4.0]) == (4.0, 0.0)
    assert mean_std([1.0, float("nan"), 3.0])[0] == pytest.approx(2.0)
    assert all(math.isnan(x) for x in mean_std([]))


def test_zero_shot_table_means_and_stds():
    tabs = zero_shot_tables(fake_results(), source="home")
    main = {r["method"]: r for r in tabs["main"]}
    # PCM unseen minFDE per seed: (2 + 3)/2 + 0.2 s = 2.5, 2.7, 2.9 -> mean 2.7, std 0.2
    m, s = main["PCM-lite"]["minFDE6"]
    assert m == pytest.approx(2.7) and s == pytest.approx(0.2)
    # Wayformer: (3 + 5)/2 + s = 4, 5, 6 -> 5 ± 1
    assert main["Wayformer-lite"]["minFDE6"] == pytest.approx((5.0, 1.0))
    assert main["Constant velocity"]["minFDE6"] == pytest.approx((7.0, 0.0))
    assert main["PCM-lite"]["minADE6"][0] == pytest.approx(1.35)
    assert set(METRICS) <= set(main["PCM-lite"]) and main["PCM-lite"]["seeds"] == 3
    # the in-domain reference is kept apart from the unseen average
    gap = {r["method"]: r for r in tabs["gap"]}
    assert gap["Wayformer-lite"]["in_domain"] == pytest.approx((0.9, 0.0))
    assert gap["Wayformer-lite"]["gap"][0] == pytest.approx(np.mean([4 / 0.9 - 1, 5 / 0.9 - 1, 6 / 0.9 - 1]))
    cities = {r["method"]: r for r in tabs["cities"]}
    assert cities["PCM-lite"]["a"] == pytest.approx((2.2, 0.2)) and "home" in cities["PCM-lite"]
    assert relative_margin(2.7, 5.0) == pytest.approx(0.46)


def test_summarize_method_single_seed_has_zero_std():
    s = summarize_method({0: {"home": fake_city(1.0), "a": fake_city(2.0)}}, "home")
    assert s["unseen"]["minFDE6"] == (2.0, 0.0) and s["in_domain"]["minFDE6"] == (1.0, 0.0)


def test_run_key_shares_identical_configs(tmp_path):
    base = lite()
    pcm = run_key(variant_config(base, "pcm", 0), tmp_path, None)
    assert run_key(variant_config(base, "pcm", 0, k=0.5, lambda_do=1.0), tmp_path, None) == pcm  # sweep point
    assert run_key(variant_config(base, "pcm", 0, k=0.2), tmp_path, None) != pcm
    assert run_key(variant_config(base, "pcm", 1), tmp_path, None) != pcm
    wf = run_key(variant_config(base, "wayformer", 0), tmp_path, None)
    # k and lambda do not enter a model without the disentangled encoder
    assert run_key(variant_config(base, "wayformer", 0, k=0.2), tmp_path, None) == wf
    assert run_key(variant_config(base, "pcm_no_ode", 0), tmp_path, None) not in (pcm, wf)


def test_reproduce_tiny_end_to_end(tmp_path, monkeypatch):
    """`pcm-lite reproduce --tiny`: a few generated scenarios per city; every table, figure, the summary."""
    pytest.importorskip("pcm_lite.data.synthetic")
    from pcm_lite.cli.main import main

    monkeypatch.setenv("PCM_LITE_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "results"
    args = ["reproduce", "--tiny", "--out", str(out), "--no-progress"]
    assert main([*args, "--threads", "1", "--jobs", "1"]) == 0
    for name in ("zero_shot", "zero_shot_all", "zero_shot_cities", "shift", "overlap", "extrapolation",
                 "extrapolation_cities", "ablation", "k_sensitivity", "lambda_sensitivity", "manoeuvre",
                 "latency"):
        assert (out / f"{name}.md").is_file() and (out / f"{name}.csv").is_file(), name
    for fig in ("qualitative", "zero_shot_cities", "overlap", "ablation", "k_sensitivity",
                "lambda_sensitivity",
                "latency", "loss_curves"):
        assert (out / "figures" / f"{fig}.png").stat().st_size > 1000, fig
    # generated train and test splits never share a scene; only the source dataset (and, for the
    # extrapolation test, the source city) is trained on
    from pcm_lite.data.scenarionet import read_dataset_summary

    dbs = sorted((out / "_data").iterdir())
    train = [d for d in dbs if "_train_" in d.name]
    assert sorted(d.name.split("_")[0] for d in train) == ["dataset-source", "gridtown"]
    test_ids = set().union(*(read_dataset_summary(d)[0] for d in dbs if "_test_" in d.name))
    train_ids = set().union(*(read_dataset_summary(d)[0] for d in train))
    assert len(dbs) == 2 + 3 + 4 and test_ids and not train_ids & test_ids
    zs = (out / "zero_shot.md").read_text()
    for method in ("PCM-lite", "Wayformer-lite", "Constant velocity", "CTRV"):
        assert f"| {method} |" in zs
    assert " ± " in zs and "TINY RUN" in zs
    man = (out / "manoeuvre.md").read_text()
    header = man.splitlines()[2]
    assert "source (in-domain)" in man and "straight < 10°" in man and "turn > 45°" in man
    assert all(m in header for m in ("PCM-lite", "Wayformer-lite", "Constant velocity", "CTRV"))
    summary = (out / "SUMMARY.md").read_text()
    assert "What these numbers mean" in summary and "Ablation" in summary and "TINY RUN" in summary
    assert "smoke run" in summary and "NOT met" not in summary and "load average" in summary
    assert "minFDE6 by manoeuvre" in summary
    assert "Extrapolation stress test" in summary and "Does the shift bite?" in summary
    # shared runs: PCM seed 0 (k = 0.5, lambda = 1) serves the zero-shot table, the ablation and both sweeps,
    # so PCM at seed 0 trains 3 times (default, k = 0.2, lambda = 0) and 8 runs fill 12 table cells; the
    # extrapolation test trains PCM-lite and Wayformer-lite once more on its city
    runs = sorted(p.name for p in (out / "runs").iterdir())
    assert len(runs) == 8 + 2
    assert sum(r.startswith("pcm_") and r.endswith("_s0") and not r.startswith("pcm_no") for r in runs) == 4
    # a second call reuses every finished run (through the process pool of --jobs 2)
    import json

    assert main([*args, "--jobs", "2", "--skip", "latency", "figures"]) == 0
    runs_info = json.loads((out / "summary.json").read_text())["runs"]
    assert runs_info and all(r["reused"] for r in runs_info.values())


def test_reproduce_only_latency_trains_nothing(tmp_path):
    from pcm_lite.cli.main import main

    out = tmp_path / "lat"
    assert main(["reproduce", "--tiny", "--only", "latency", "--out", str(out), "--threads", "1"]) == 0
    md = (out / "latency.md").read_text()
    assert "| PCM-lite |" in md and "| Constant velocity |" in md and not (out / "runs").exists()
    assert (out / "figures" / "latency.png").is_file()


def test_heading_change_bins_straight_gentle_turn_and_stopped():
    from pcm_lite.experiments.tables import MANOEUVRE_BINS, heading_change_deg

    t = np.arange(1, 61, dtype=float) * 0.5  # (60,) metres along the path
    straight = np.stack([t, 0 * t], -1)
    ang = np.radians(np.linspace(0, 30, 60))
    gentle = np.stack([np.cumsum(0.5 * np.cos(ang)), np.cumsum(0.5 * np.sin(ang))], -1)
    right = np.concatenate([straight[:30], straight[29] + np.stack([0 * t[:30], -t[:30]], -1)])  # 90° right
    stopped = np.zeros((60, 2))
    target = np.stack([straight, gentle, right, stopped])  # (4, 60, 2)
    mask = np.ones((4, 60), dtype=bool)
    dh = heading_change_deg(target, mask)
    assert dh == pytest.approx([0.0, 30.0, 90.0, 0.0], abs=0.6)
    mask[2, 30:] = False  # the turn unobserved: the last valid pair still heads straight
    mask[1, 58] = False  # a gap: the last pair with both ends valid is (56, 57), at ~29°
    dh2 = heading_change_deg(target, mask)
    assert dh2[2] == pytest.approx(0.0, abs=1e-6) and 28.0 < dh2[1] < 30.0
    assert heading_change_deg(target[:1], np.zeros((1, 60), dtype=bool))[0] == 0.0  # nothing valid
    labels = [next(lab for lab, lo, hi in MANOEUVRE_BINS if lo <= d < hi) for d in dh]
    assert labels == ["straight < 10°", "gentle 10-45°", "turn > 45°", "straight < 10°"]


def test_course_data_bundled_sample_and_a_missing_source():
    from pcm_lite import paths
    from pcm_lite.experiments.plans import course_data

    if not (paths.sample_dir() / "gridtown" / "train").is_dir():
        pytest.skip("no bundled data/sample in this copy")
    data, source, origin = course_data(None)
    assert source == next(iter(data)) == "gridtown" and origin == "the bundled data/sample"
    assert set(data["oldtown"]) == {"train", "test"}
    assert course_data("riverside")[1] == "riverside"
    with pytest.raises(ValueError, match="atlantis.*cities"):
        course_data("atlantis")


# ------------------------------------------------------------------------------------------------------
# what a run says about its numbers
# ------------------------------------------------------------------------------------------------------
def headline(pcm: float, wf: float, cv: float) -> dict:
    """Headline numbers of a summary with these unseen minFDE6 means."""
    from pcm_lite.experiments.tables import headline_numbers

    return headline_numbers({"PCM-lite": {"unseen": {"minFDE6": (pcm, 0.0)}},
                             "Wayformer-lite": {"unseen": {"minFDE6": (wf, 0.0)}},
                             "Constant velocity": {"unseen": {"minFDE6": (cv, 0.0)}}})


def test_closing_note_calls_a_quick_run_a_smoke_run(tmp_path):
    from pcm_lite.experiments.plans import full_plan, quick_plan
    from pcm_lite.experiments.reproduce import closing_note

    h = headline(10.175, 24.318, 8.603)  # a quick run: PCM-lite worse than constant velocity
    quick = closing_note(quick_plan(), h, {"total": 42.0}, 8, tmp_path / "SUMMARY.md")
    assert quick.startswith("QUICK RUN: a smoke run, not a result")
    assert "18.3 % above constant velocity" in quick and "58.2 % below Wayformer-lite" in quick
    assert "pcm-lite reproduce" in quick and str(tmp_path / "SUMMARY.md") in quick
    assert "NOT met" not in quick and "bar" not in quick.lower().replace("bars", "")
    full = closing_note(full_plan(), headline(7.208, 8.681, 7.620), {"total": 2413.0}, 20, tmp_path / "S.md")
    assert full.startswith("Full reproduction (3 seeds")
    assert "17.0 % below Wayformer-lite" in full and "(reached)" in full and "(not reached)" in full
    assert "smoke" not in full


def test_summarize_method_keeps_the_tables_city_order():
    per_seed = {0: {"home": fake_city(1.0), "zeta": fake_city(2.0), "alpha": fake_city(3.0)}}
    assert list(summarize_method(per_seed, "home")["cities"]) == ["home", "zeta", "alpha"]


# ------------------------------------------------------------------------------------------------------
# figures: honest axes, legends outside, grids without empty panels
# ------------------------------------------------------------------------------------------------------
def _summary(n_seeds: int) -> dict:
    seeds = list(range(n_seeds))
    res = {"PCM-lite": {s: {c: fake_city(2.0 + 0.3 * s + i) for i, c in enumerate(("home", "zeta", "alpha"))}
                        for s in seeds},
           "Constant velocity": {s: {c: fake_city(4.0) for c in ("home", "zeta", "alpha")} for s in seeds}}
    return zero_shot_tables(res, "home")["summary"]


def _errorbars(ax) -> int:
    from matplotlib.container import ErrorbarContainer

    return sum(isinstance(c, ErrorbarContainer) for c in ax.containers)


def test_city_bars_keep_the_order_start_at_zero_and_draw_spread_only_with_seeds():
    import matplotlib

    matplotlib.use("Agg")
    from pcm_lite.experiments.figures import plot_city_bars

    fig = plot_city_bars(_summary(1), "home")
    ax = fig.axes[0]
    assert [t.get_text().split("\n")[0] for t in ax.get_xticklabels()] == ["home", "zeta", "alpha"]
    assert ax.get_ylim()[0] == 0.0 and _errorbars(ax) == 0  # one seed: nothing to draw a spread from
    legend = ax.get_legend()
    fig.canvas.draw()
    assert legend.get_window_extent().x0 >= ax.get_window_extent().x1 - 1  # the legend is right of the data
    ordered = plot_city_bars(_summary(3), "home", cities=["alpha", "home", "zeta"]).axes[0]
    assert [t.get_text().split("\n")[0] for t in ordered.get_xticklabels()] == ["alpha", "home", "zeta"]
    assert _errorbars(ordered) == 1  # PCM-lite's seeds spread; constant velocity's do not


def test_sweep_axes_start_at_zero_without_offset_and_show_the_seed_band():
    import matplotlib

    matplotlib.use("Agg")
    from pcm_lite.experiments.figures import plot_sweep

    rows = [{"k": k, "minADE6": (4.0985 + 1e-4 * i, 0.0), "minFDE6": (10.17 + 3e-4 * i, 0.0)}
            for i, k in enumerate((0.2, 0.5, 0.8))]
    fig = plot_sweep(rows, "k")
    fig.canvas.draw()
    for ax in fig.axes:
        lo, hi = ax.get_ylim()
        assert lo == 0.0 and hi > 10.0 if "FDE" in ax.get_ylabel() else hi > 4.0
        assert ax.yaxis.get_major_formatter().get_offset() == ""  # no '+1.0174e1'
    assert "not measured" in fig._suptitle.get_text()
    noise = {"minADE6": (4.1, 0.1, 3), "minFDE6": (10.2, 0.27, 3)}
    banded = plot_sweep(rows, "k", noise=noise)
    assert "3 seeds" in banded._suptitle.get_text()
    for ax in banded.axes:
        assert any(p.get_label().startswith("PCM-lite seed spread") for p in ax.patches)


def test_loss_curves_tick_whole_epochs():
    import matplotlib

    matplotlib.use("Agg")
    from pcm_lite.experiments.figures import plot_loss_curves

    hist = [{"epoch": e, "train_loss": 100.0 / e, "val_minFDE6": 5.0 - 0.2 * e} for e in (1, 2, 3, 4)]
    fig = plot_loss_curves({"PCM-lite": hist, "Wayformer-lite": hist})
    fig.canvas.draw()
    for ax in fig.axes:
        ticks = [t for t in ax.get_xticks() if ax.get_xlim()[0] <= t <= ax.get_xlim()[1]]
        assert ticks and all(float(t).is_integer() for t in ticks)
    assert fig.axes[1].get_ylim()[0] == 0.0


@pytest.mark.parametrize("n, shape", [(1, (1, 1)), (2, (1, 2)), (3, (1, 3)), (4, (2, 2)), (6, (2, 3)),
                                      (5, (2, 3)), (8, (2, 4))])
def test_grid_shape_has_no_empty_panels_where_a_full_grid_exists(n, shape):
    from pcm_lite.experiments.figures import grid_shape

    assert grid_shape(n) == shape


def test_prediction_figure_draws_one_panel_per_sample():
    import matplotlib
    import torch

    matplotlib.use("Agg")
    from pcm_lite.data.testing import random_batch
    from pcm_lite.experiments.figures import plot_predictions

    for B, spare in ((4, 0), (5, 1)):
        batch = random_batch(lite().features, B, torch.Generator().manual_seed(1))
        T = batch.target.shape[1]
        preds = {"PCM-lite": {"traj": torch.zeros(B, 6, T, 2)}, "CTRV": {"traj": torch.ones(B, 6, T, 2)}}
        fig = plot_predictions(batch, preds)
        drawn = [ax for ax in fig.axes if ax.axison]
        assert len(drawn) == B and len(fig.axes) == B + spare
        assert len(fig.legends) == (0 if spare else 1)  # the legend takes the spare cell or sits below
