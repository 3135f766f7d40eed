"""Tests of the UniTraj metrics against hand-computed examples; off-road rate and smoothness."""

import math

import numpy as np
import pytest
import torch

from pcm_lite.config import FeatureConfig
from pcm_lite.data.canonical import canonicalize
from pcm_lite.data.dataset import collate
from pcm_lite.data.features import featurize_scenario
from pcm_lite.data.synthetic import generate_scenario
from pcm_lite.evaluation.metrics import (
    DEFAULT_HALF_WIDTH,
    METRICS,
    PARTIAL_METRICS,
    aggregate,
    compute_metrics,
    curvature_rate_p95,
    jerk_p95,
    offroad_share,
)

CORE = [k for k in METRICS if k not in PARTIAL_METRICS]


def example():
    """B = 2, m = 2, T = 4. Sample 1 has only its first two future steps valid."""
    target = torch.zeros(2, 4, 2)
    target[:, :, 0] = torch.arange(1, 5).float()  # x = 1, 2, 3, 4
    mask = torch.tensor([[True, True, True, True], [True, True, False, False]])
    traj = torch.zeros(2, 2, 4, 2)
    traj[:, :, :, 0] = target[:, None, :, 0]
    traj[:, 0, :, 1] = torch.tensor([0.0, 1.0, 2.0, 3.0])  # mode 0: y error 0, 1, 2, 3
    traj[:, 1, :, 1] = 1.5  # mode 1: y error 1.5 everywhere
    logits = torch.log(torch.tensor([[1.0, 3.0], [1.0, 1.0]]))  # p = (0.25, 0.75) and (0.5, 0.5)
    return traj, logits, target, mask


def test_hand_computed_example_with_a_partial_mask():
    traj, logits, target, mask = example()
    m = compute_metrics(traj, logits, target, mask)
    assert set(m) == set(METRICS)
    # sample 0: ADE mode0 = 1.5, mode1 = 1.5 -> 1.5 ; FDE mode0 = 3, mode1 = 1.5 -> 1.5 (mode 1)
    assert float(m["minADE6"][0]) == pytest.approx(1.5)
    assert float(m["minFDE6"][0]) == pytest.approx(1.5)
    assert float(m["brier_minFDE"][0]) == pytest.approx(1.5 + (1 - 0.75) ** 2)
    assert float(m["miss_rate"][0]) == 0.0
    # sample 1: valid steps 0, 1 only. ADE mode0 = 0.5, mode1 = 1.5 -> 0.5
    # FDE at the LAST VALID step (index 1): mode0 = 1, mode1 = 1.5 -> 1 (mode 0, p = 0.5)
    assert float(m["minADE6"][1]) == pytest.approx(0.5)
    assert float(m["minFDE6"][1]) == pytest.approx(1.0)
    assert float(m["brier_minFDE"][1]) == pytest.approx(1.0 + 0.25)


def test_miss_threshold_and_five_channel_input():
    traj, logits, target, mask = example()
    m_tight = compute_metrics(traj, logits, target, mask, miss_threshold=1.2)
    assert m_tight["miss_rate"].tolist() == [1.0, 0.0]  # 1.5 > 1.2, 1.0 <= 1.2
    traj5 = torch.cat([traj, torch.randn(2, 2, 4, 3)], dim=-1)  # log sigma / rho are ignored
    m2, m5 = compute_metrics(traj, logits, target, mask), compute_metrics(traj5, logits, target, mask)
    for k in METRICS:
        assert torch.allclose(m2[k], m5[k], equal_nan=True)


def test_brier_with_a_known_softmax():
    target = torch.zeros(1, 3, 2)
    traj = torch.zeros(1, 3, 3, 2)
    traj[0, 1, :, 0] = 0.5
    traj[0, 2, :, 0] = 2.0
    logits = torch.tensor([[2.0, 0.0, -1.0]])
    p0 = math.exp(2.0) / (math.exp(2.0) + 1 + math.exp(-1.0))
    m = compute_metrics(traj, logits, target, torch.ones(1, 3, dtype=torch.bool))
    assert float(m["minFDE6"][0]) == pytest.approx(0.0)
    assert float(m["brier_minFDE"][0]) == pytest.approx((1 - p0) ** 2, rel=1e-5)


def test_empty_future_gives_nan_and_is_counted_by_aggregate():
    traj, logits, target, mask = example()
    mask[1] = False
    m = compute_metrics(traj, logits, target, mask)
    assert all(math.isnan(float(m[k][1])) for k in METRICS)
    assert all(math.isfinite(float(m[k][0])) for k in CORE)
    assert math.isnan(float(m["offroad_rate"][0]))  # no map given: nothing to judge, not a zero
    table = aggregate(m, ["a", "b"])
    assert table["all"]["n"] == 1 and table["all"]["n_excluded"] == 1
    assert table["all"]["minFDE6"] == pytest.approx(1.5)
    assert table["b"]["n"] == 0 and math.isnan(table["b"]["minADE6"])


def test_aggregate_is_sample_weighted():
    per = {"minADE6": torch.tensor([1.0, 2.0, 3.0, 10.0]), "minFDE6": np.array([0.0, 0.0, 0.0, 4.0])}
    table = aggregate(per, ["city_a", "city_a", "city_a", "city_b"])
    assert list(table) == ["all", "city_a", "city_b"]
    assert table["all"]["minADE6"] == pytest.approx(4.0)  # (1 + 2 + 3 + 10) / 4, not (2 + 10) / 2
    assert table["city_a"]["minADE6"] == pytest.approx(2.0)
    assert table["city_b"]["minFDE6"] == pytest.approx(4.0)
    assert table["all"]["n"] == 4 and table["city_a"]["n"] == 3
    assert set(aggregate(per, None)) == {"all"}
    with pytest.raises(ValueError, match="group names"):
        aggregate(per, ["a"])


def test_shape_errors_name_the_field():
    traj, logits, target, mask = example()
    with pytest.raises(ValueError, match="traj"):
        compute_metrics(traj[..., :1], logits, target, mask)
    with pytest.raises(ValueError, match="logits"):
        compute_metrics(traj, logits[:, :1], target, mask)


# ------------------------------------------------------------------------------------------------------------
# off-road rate and smoothness


def tiny_batch(raw: dict, cfg: FeatureConfig | None = None):
    """The samples of one raw scenario dict, collated."""
    samples, _ = featurize_scenario(canonicalize(raw, source="t.pkl"), cfg or FeatureConfig())
    return collate(samples)


def test_lane_width_reaches_the_sample_and_a_missing_one_takes_the_default(tiny_raw_scenario):
    raw = tiny_raw_scenario(0)
    for fid in ("100", "101", "102"):
        n = len(raw["map_features"][fid]["polyline"])
        raw["map_features"][fid]["width"] = np.full((n, 2), 1.6, dtype=np.float32)  # [left, right] halves
    batch = tiny_batch(raw)
    lane = (batch.map[:, :, 0, 4] > 0.5) & batch.map_mask.any(-1)  # is_lane
    assert batch.map_half_width.shape == batch.map_mask.shape[:2]
    assert torch.allclose(batch.map_half_width[lane], torch.tensor(1.6))
    assert (batch.map_half_width[~lane] == 0).all()
    assert (tiny_batch(tiny_raw_scenario(0)).map_half_width == 0).all()  # no width in the file: 0 stored
    assert DEFAULT_HALF_WIDTH == pytest.approx(1.75)


def test_offroad_is_zero_for_the_truth_on_a_straight_road_and_one_far_off_it(tiny_raw_scenario):
    batch = tiny_batch(tiny_raw_scenario(0))  # lanes along y = 0 and y = 3.5, cars driving on them
    args = (batch.map, batch.map_mask, batch.map_half_width, 80.0)
    assert (offroad_share(batch.target, batch.target_mask, *args) == 0).all()
    off = batch.target + torch.tensor([0.0, 20.0])  # 20 m to the side, within the radius
    assert (offroad_share(off, batch.target_mask, *args) == 1).all()
    far = batch.target + torch.tensor([0.0, 300.0])  # beyond the map radius: not judged
    assert torch.isnan(offroad_share(far, batch.target_mask, *args)).all()
    # 2.5 m beside the lane centre: off with the default half width 1.75, on with a 3 m half width
    side = batch.target + torch.tensor([0.0, -2.5])
    assert (offroad_share(side, batch.target_mask, *args) == 1).all()
    wide = torch.full_like(batch.map_half_width, 3.0)
    assert (offroad_share(side, batch.target_mask, batch.map, batch.map_mask, wide, 80.0) == 0).all()
    no_lane = batch.map.clone()
    no_lane[..., 4] = 0.0  # no polyline is a lane: nothing to judge
    assert torch.isnan(offroad_share(batch.target, batch.target_mask, no_lane, batch.map_mask)).all()


def test_ground_truth_of_a_generated_city_stays_on_the_road():
    batch = tiny_batch(generate_scenario("gridtown", seed=0, index=0))
    B = len(batch)
    m = compute_metrics(batch.target[:, None].expand(-1, 6, -1, -1), torch.zeros(B, 6), batch.target,
                        batch.target_mask, map_feats=batch.map, map_mask=batch.map_mask,
                        map_half_width=batch.map_half_width, map_radius=80.0)
    gt = m["gt_offroad_rate"]
    assert torch.isfinite(gt).any() and float(gt.nanmean()) <= 0.02
    assert torch.allclose(m["offroad_rate"], gt, equal_nan=True)  # the best mode is the truth itself


def test_jerk_and_curvature_rate_of_known_paths():
    t = torch.arange(1, 61) * 0.1  # (T,)
    valid = torch.ones(1, 60, dtype=torch.bool)
    line = torch.stack([10.0 * t, torch.zeros_like(t)], -1)[None]  # constant velocity from the anchor
    assert float(jerk_p95(line, valid)) == pytest.approx(0.0, abs=0.1)  # float32 positions: ~0.03
    assert float(curvature_rate_p95(line, valid)) == pytest.approx(0.0, abs=1e-4)
    cubic = torch.stack([10.0 * t + t**3, torch.zeros_like(t)], -1)[None]  # third derivative 6 m/s^3
    assert float(jerk_p95(cubic, valid)) == pytest.approx(6.0, rel=2e-2)
    r, v = 50.0, 10.0  # a circle: constant curvature, zero curvature rate
    circle = torch.stack([r * torch.sin(v * t / r), r * (1 - torch.cos(v * t / r))], -1)[None]
    assert float(curvature_rate_p95(circle, valid)) == pytest.approx(0.0, abs=1e-3)
    zigzag = line.clone()
    zigzag[0, ::2, 1] += 0.2  # 0.2 m step-to-step wobble
    assert float(jerk_p95(zigzag, valid)) > 100 * float(jerk_p95(cubic, valid))
    assert float(curvature_rate_p95(zigzag, valid)) > 1.0
    slow = line * 0.1  # 1 m/s: below MIN_CURVATURE_SPEED, curvature not measured
    assert torch.isnan(curvature_rate_p95(slow, valid)).all()
    short = torch.zeros(1, 60, dtype=torch.bool)
    short[0, :2] = True  # two valid steps + the anchor: no jerk to take
    assert torch.isnan(jerk_p95(line, short)).all()


def test_partial_metrics_do_not_exclude_a_sample():
    per = {"minFDE6": np.array([1.0, 3.0]), "offroad_rate": np.array([0.5, math.nan])}
    row = aggregate(per)["all"]
    assert row["n"] == 2 and row["n_excluded"] == 0 and row["n_offroad"] == 1
    assert row["minFDE6"] == pytest.approx(2.0) and row["offroad_rate"] == pytest.approx(0.5)
