"""Drivable modes and the probes of a trained PCM: the rollout-frame heads of the decoder, the off-road rate
over all modes, the scene bootstrap, early stopping, the marking's counterfactual and the latent probes."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
import torch
from test_train import TinyModel, fake_collate, fake_samples, tiny_cfg, tiny_loss

from pcm_lite.config import get_config
from pcm_lite.data.batch import MAP_FEATURES, MAP_TYPES
from pcm_lite.data.canonical import canonicalize
from pcm_lite.data.dataset import collate
from pcm_lite.data.features import featurize_scenario
from pcm_lite.data.synthetic import generate_scenario
from pcm_lite.evaluation.metrics import compute_metrics
from pcm_lite.evaluation.probes import RolloutOnly, latent_sensitivity, marking_reliance, without_marking
from pcm_lite.experiments.tables import scene_bootstrap
from pcm_lite.model.decoder import MAX_LATERAL_OFFSET, CausalODEDecoder
from pcm_lite.model.pcm import build_model
from pcm_lite.training.loop import train
from pcm_lite.training.resume import epochs_since_best, run_finished

T = 60


def _decoder(basis: str, seed: int = 0, std: float = 0.3):
    torch.manual_seed(seed)
    cfg = get_config("lite").replace(residual_basis=basis, d=16, num_heads=2, dec_layers=1, ode_hidden=16)
    dec = CausalODEDecoder(cfg.model, T).eval()
    return dec, cfg


@pytest.mark.parametrize("basis", ["control", "frenet"])
def test_untrained_rollout_frame_heads_predict_the_rollout(basis):
    dec, _ = _decoder(basis)
    with torch.no_grad():
        s0 = torch.tensor([[0.0, 0.0, 0.0, 7.0], [0.0, 0.0, 0.0, 0.0]])
        S = dec.rollout(s0)
        traj = dec(torch.randn(2, 5, 16), S)["traj"]
    assert torch.allclose(traj[..., :2], S[..., :2], atol=1e-6)


def test_control_head_modes_move_along_their_heading_and_never_backwards():
    dec, _ = _decoder("control")
    with torch.no_grad():
        dec.head.weight.normal_(0, 0.5)
        dec.head.bias.normal_(0, 0.5)
        s0 = torch.tensor([[0.0, 0.0, 0.0, 9.0], [0.0, 0.0, 0.0, 3.0]])
        S = dec.rollout(s0)
        h = torch.randn(2, S.shape[1], 16)
        mu = dec.head.positions(h, S)  # (B, m, T, 2)
        off = dec.head.offsets(h)
    theta = S[..., 2] + math.pi / 2 * torch.tanh(off[..., 0])
    step = torch.diff(torch.cat([torch.zeros_like(mu[..., :1, :]), mu], -2), dim=-2)  # (B, m, T, 2)
    mid = theta.clone()
    mid[..., 1:] = 0.5 * (theta[..., 1:] + theta[..., :-1])
    # the trapezoid step is the mean of two headings' velocities: its direction is within the heading change
    along = step[..., 0] * torch.cos(mid) + step[..., 1] * torch.sin(mid)
    across = -step[..., 0] * torch.sin(mid) + step[..., 1] * torch.cos(mid)
    assert (along >= -1e-4).all(), "a control-head mode moved backwards"
    dtheta = torch.diff(theta, dim=-1).abs().max()
    assert (across.abs() <= step.norm(dim=-1) * (float(dtheta) + 0.05) + 1e-4).all()
    assert not torch.allclose(mu, S[..., :2]), "random weights must correct the rollout"


def test_control_head_a_car_at_rest_does_not_slide_sideways():
    dec, _ = _decoder("control")
    with torch.no_grad():
        dec.head.bias.zero_()
        w = dec.head.weight.view(dec.head.size, 2, -1)
        w.normal_(0, 1.0)
        w[:, 1].zero_()  # heading corrections only, no speed correction
        s0 = torch.zeros(1, 4)  # standing car
        S = dec.rollout(s0)
        S[..., 3] = 0.0  # and its rollout stays at rest
        S[..., :2] = 0.0
        mu = dec.head.positions(torch.randn(1, S.shape[1], 16), S)
    assert mu.abs().max() < 1e-6


def test_frenet_head_bounds_the_across_track_offset():
    dec, _ = _decoder("frenet")
    with torch.no_grad():
        dec.head.weight.normal_(0, 3.0)
        S = dec.rollout(torch.tensor([[0.0, 0.0, 0.0, 8.0]]))
        mu = dec.head.positions(torch.randn(1, S.shape[1], 16) * 5, S)
    d = mu - S[..., :2]
    across = -d[..., 0] * torch.sin(S[..., 2]) + d[..., 1] * torch.cos(S[..., 2])
    assert across.abs().max() <= MAX_LATERAL_OFFSET + 1e-4


def test_unknown_residual_basis_is_refused():
    cfg = get_config("lite").replace(residual_basis="wiggly")
    with pytest.raises(ValueError, match="residual_basis"):
        build_model("pcm", cfg)


def _lane_batch(B: int = 1, P: int = 2):
    """A map with one straight lane along x (half width 1.75 m) from -50 to 50 m, and a free slot (so that the
    map is complete out to the map radius)."""
    L = 11
    m = torch.zeros(B, P, L, len(MAP_FEATURES))
    m[..., 0] = torch.linspace(-50, 50, L)
    m[..., 2] = 1.0
    m[..., MAP_FEATURES.index("is_lane")] = 1.0
    mask = torch.ones(B, P, L, dtype=torch.bool)
    mask[:, 1:] = False
    return m, mask


def test_offroad_over_all_modes():
    mp, mm = _lane_batch()
    t = torch.arange(1, T + 1) * 0.5  # up to 30 m along the lane
    traj = torch.zeros(1, 6, T, 2)
    traj[..., 0] = t
    traj[:, 3:, :, 1] = 10.0  # three modes 10 m beside the lane: every point off-road
    target = traj[:, 0].clone()
    out = compute_metrics(traj, torch.zeros(1, 6), target, torch.ones(1, T, dtype=torch.bool),
                          map_feats=mp, map_mask=mm, map_radius=80.0)
    assert float(out["offroad_rate"]) == pytest.approx(0.0)  # the best mode is on the lane
    assert float(out["offroad_all_modes"]) == pytest.approx(0.5)
    assert float(out["offroad_modes_25"]) == pytest.approx(0.5)
    nomap = compute_metrics(traj, torch.zeros(1, 6), target, torch.ones(1, T, dtype=torch.bool))
    assert math.isnan(float(nomap["offroad_all_modes"]))


def test_scene_bootstrap_interval():
    rng = np.random.default_rng(0)
    scenes = np.repeat([f"s{i}" for i in range(20)], 10)
    values = rng.normal(1.0, 1.0, size=200) + np.repeat(rng.normal(0, 0.5, 20), 10)
    mean, lo, hi = scene_bootstrap(values, scenes)
    assert lo < mean < hi and hi - lo < 1.5
    one = scene_bootstrap([1.0, 2.0, 3.0], ["a", "a", "a"])
    assert one == pytest.approx((2.0, 2.0, 2.0))
    assert all(math.isnan(v) for v in scene_bootstrap([math.nan], ["a"]))


def test_epochs_since_best_and_a_finished_early_stopped_run():
    hist = [{"val_brier_minFDE": v} for v in (5.0, 4.0, 4.5, 4.2, 4.1)]
    assert epochs_since_best(hist) == 3
    assert epochs_since_best([]) == 0 and epochs_since_best([{"train_loss": 1.0}]) == 0
    ck = {"global_step": 50, "total_steps": 100, "metrics": hist, "config": {"train": {"patience": 3}}}
    assert run_finished(ck)
    assert not run_finished(dict(ck, config={"train": {"patience": 4}}))
    assert not run_finished(dict(ck, config={"train": {"patience": 0}}))
    assert run_finished(dict(ck, global_step=100, config={"train": {"patience": 0}}))


def test_training_stops_early_and_a_resume_trains_no_more(tmp_path):
    cfg = tiny_cfg(epochs=40)
    cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, patience=1, lr=3e-2))
    kw = dict(model_name="pcm", model=TinyModel(dropout=0.0), loss_fn=tiny_loss, collate_fn=fake_collate,
              progress=False)
    res = train(cfg, fake_samples(8, 3), out_dir=tmp_path, **kw)
    hist = json.loads((tmp_path / "history.json").read_text())
    assert res["stopped_early"] and res["completed"] and len(hist) < 40
    assert epochs_since_best(hist) == 1
    again = train(cfg, fake_samples(8, 3), out_dir=tmp_path, resume=tmp_path / "last.pt", **kw)
    assert again["steps"] == res["steps"], "a resumed early-stopped run must not train further"


def test_datasets_write_no_stop_sign_and_the_marking_has_its_own_type():
    assert "speed_bump" in MAP_TYPES and "driveway" in MAP_TYPES
    types = [f["type"] for f in generate_scenario("gridtown", 5, 0, style="source")["map_features"].values()]
    assert "STOP_SIGN" not in types
    plain = [f["type"] for f in generate_scenario("gridtown", 5, 0)["map_features"].values()]
    assert "SPEED_BUMP" not in plain  # the plain city keeps its own conventions (no marking)


def _model_and_batch():
    cfg = get_config("lite")
    samples = []
    for i in range(6):
        sc = generate_scenario("gridtown", 11, i, style="source")
        samples += featurize_scenario(canonicalize(sc), cfg.features)[0]
        if len(samples) >= 8:
            break
    torch.manual_seed(0)
    model = build_model("pcm", cfg.replace(d=16, num_heads=2, dec_layers=1, ode_hidden=16, num_latents=4))
    with torch.no_grad():
        model.decoder.head.weight.normal_(0, 0.1)
    return model.eval(), collate(samples[:8])


def test_counterfactual_without_marking_and_the_probes():
    model, batch = _model_and_batch()
    ch = MAP_FEATURES.index("is_speed_bump")
    has = (batch.map[..., 0, ch] > 0.5) & batch.map_mask.any(-1)
    assert has.any(), "the source's stop approaches carry the marking"
    cf = without_marking(batch)
    assert not ((cf.map[..., 0, ch] > 0.5) & cf.map_mask.any(-1)).any()
    assert torch.equal(cf.map_mask | has[..., None], batch.map_mask | has[..., None])  # nothing else removed
    rel = marking_reliance(model, [batch])
    assert rel["n"] == int(has.any(-1).sum()) and rel["shift"] >= 0 and math.isfinite(rel["minFDE6"])
    ro = RolloutOnly(model)(batch)
    with torch.no_grad():
        out = model(batch)
    assert torch.allclose(ro["traj"][..., :2], out["rollout"][..., :2])
    sens = latent_sensitivity(model, [batch], draws=1)
    assert sens["n"] == len(batch) and sens["z_minus"] >= 0 and sens["z_plus"] >= 0
    with pytest.raises(ValueError, match="neural ODE"):
        RolloutOnly(build_model("wayformer", get_config("lite")))
