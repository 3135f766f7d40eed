"""Tests of pcm_lite.model.pcm: the PCM forward contract, the intervened branch, masks, ablations, sizes."""

import itertools

import pytest
import torch

from pcm_lite.config import lite, paper
from pcm_lite.data.testing import random_batch
from pcm_lite.model.disentangle import num_invariant
from pcm_lite.model.pcm import MODEL_VARIANTS, PCM, build_model, count_parameters, wayformer_lite


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)
    torch.manual_seed(0)


def _batch(cfg, B=3, seed=0):
    return random_batch(cfg.features, B, torch.Generator().manual_seed(seed))


def _surrogate_loss(out, batch):
    """A GMM-free stand-in that touches every output (the real Eq. 7 is tested in test_pcm_loss_backprop)."""
    loss = (out["traj"][..., :2] - batch.target[:, None]).square().mean() * 1e-2
    loss = loss + out["traj"][..., 2:].square().mean() + out["logits"].logsumexp(-1).mean()
    if "traj_do" in out:
        loss = loss + (out["traj_do"] - out["traj"]).square().mean() + out["logits_do"].logsumexp(-1).mean()
    return loss


def test_output_contract_train_and_eval():
    cfg = lite()
    model = PCM(cfg.model)
    b = _batch(cfg)
    m = cfg.model.num_modes
    out = model.train()(b, generator=torch.Generator().manual_seed(0))
    assert set(out) == {"traj", "logits", "traj_do", "logits_do", "rollout"}
    assert out["traj"].shape == out["traj_do"].shape == (3, m, 60, 5)
    assert out["logits"].shape == out["logits_do"].shape == (3, m)
    assert out["rollout"].shape == (3, m, 60, 4)
    with torch.no_grad():
        ev = model.eval()(b)
    assert set(ev) == {"traj", "logits", "rollout"}  # eval: no intervened branch


def test_eval_mode_skips_the_intervened_branch():
    cfg = lite()
    model = PCM(cfg.model)
    seen = []
    model.encoder.register_forward_hook(lambda mod, args, out: seen.append(args[0].shape[0]))
    b = _batch(cfg, B=2)
    model.train()(b)
    with torch.no_grad():
        model.eval()(b)
    assert seen == [4, 2]  # training: original + intervened stacked (2B); eval: B only


def test_original_branch_is_unchanged_by_the_intervention():
    cfg = lite()  # dropout 0
    model = PCM(cfg.model).train()
    b = _batch(cfg)
    with torch.no_grad():
        with_do = model(b, generator=torch.Generator().manual_seed(1))
        without = model(b, intervene=False)
        enc = model.encode(b, generator=torch.Generator().manual_seed(1))
    assert "traj_do" not in without
    assert torch.allclose(with_do["traj"], without["traj"], atol=1e-5)
    assert torch.allclose(with_do["logits"], without["logits"], atol=1e-5)
    assert not torch.allclose(with_do["traj_do"], with_do["traj"], atol=1e-3)  # the intervened branch differs
    n = num_invariant(cfg.model.d, cfg.model.k)
    assert torch.equal(enc["z_m_do"][..., :n], enc["z_m"][..., :n])  # Z_M^+ untouched
    assert not torch.allclose(enc["z_m_do"][..., n:], enc["z_m"][..., n:])
    assert not torch.allclose(enc["context_do"], enc["context"], atol=1e-4)  # C~ != C


def test_generator_makes_the_intervened_branch_reproducible():
    cfg = lite()
    model = PCM(cfg.model).train()
    b = _batch(cfg)
    with torch.no_grad():
        a = model(b, generator=torch.Generator().manual_seed(3))["traj_do"]
        a2 = model(b, generator=torch.Generator().manual_seed(3))["traj_do"]
        c = model(b, generator=torch.Generator().manual_seed(4))["traj_do"]
    assert torch.equal(a, a2)
    assert not torch.allclose(a, c, atol=1e-4)


@pytest.mark.parametrize("name", ["pcm", "wayformer"])
def test_masked_agents_and_polylines_do_not_change_the_output(name):
    cfg = lite()
    model = build_model(name, cfg).eval()
    b = _batch(cfg, B=3, seed=5)
    assert (~b.agents_mask).any() and (~b.map_mask).any()
    with torch.no_grad():
        ref = model(b)
        g = torch.Generator().manual_seed(9)
        garbage_a = 1e3 * torch.randn(b.agents.shape, generator=g)
        garbage_m = 1e3 * torch.randn(b.map.shape, generator=g)
        b.agents = torch.where(b.agents_mask[..., None], b.agents, garbage_a)
        b.map = torch.where(b.map_mask[..., None], b.map, garbage_m)
        out = model(b)
    for k in ref:
        assert torch.allclose(ref[k], out[k], atol=1e-5), k


@pytest.mark.parametrize("use_ode,use_dis,residual", list(itertools.product([True, False], repeat=3)))
def test_every_ablation_runs_forward_and_backward(use_ode, use_dis, residual):
    cfg = lite().replace(use_ode=use_ode, use_disentangle=use_dis, ode_residual=residual)
    model = PCM(cfg.model).train()
    b = _batch(cfg, B=2)
    out = model(b, generator=torch.Generator().manual_seed(0))
    assert ("traj_do" in out) == use_dis and ("rollout" in out) == use_ode
    _surrogate_loss(out, b).backward()
    for n, p in model.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), n
    assert model.embed.agents.mlp[0].weight.grad.abs().sum() > 0
    assert model.embed.map.point.weight.grad.abs().sum() > 0
    assert model.encoder.latents.grad.abs().sum() > 0
    if use_ode:
        assert model.decoder.ode.dynamics.mlp.weights[0].grad.abs().sum() > 0
    else:
        assert model.decoder.ode is None and model.decoder.learned_queries.grad.abs().sum() > 0


def test_intervened_branch_backprops_into_the_encoder():
    cfg = lite()
    model = PCM(cfg.model).train()
    b = _batch(cfg, B=2)
    out = model(b, generator=torch.Generator().manual_seed(0))
    (out["traj_do"].square().mean() + out["logits_do"].logsumexp(-1).mean()).backward()  # loss on Y~ only
    for mod in (model.embed.map.point, model.embed.agents.mlp[0]):
        assert mod.weight.grad.abs().sum() > 0
    assert model.encoder.latents.grad.abs().sum() > 0


def test_pcm_loss_backprop():
    losses = pytest.importorskip("pcm_lite.model.losses")
    cfg = lite()
    model = PCM(cfg.model).train()
    b = _batch(cfg, B=4)
    out = model(b, generator=torch.Generator().manual_seed(0))
    loss, parts = losses.pcm_loss(out, b, cfg.model.lambda_do)
    assert torch.isfinite(loss)
    loss.backward()
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)
    assert model.embed.map.point.weight.grad.abs().sum() > 0


def test_attention_maps_from_the_model():
    cfg = lite()
    model = PCM(cfg.model).eval()
    with torch.no_grad():
        out = model(_batch(cfg, B=2), return_attn=True)
    a = out["attn"]
    H, N, m = cfg.model.num_heads, cfg.model.num_latents, cfg.model.num_modes
    tokens = cfg.features.max_agents + cfg.features.max_polylines
    assert [x.shape for x in a["enc_cross"]] == [(2, H, N, tokens)] * cfg.model.enc_cross_layers
    assert [x.shape for x in a["enc_self"]] == [(2, H, N, N)] * cfg.model.enc_self_layers
    assert [x.shape for x in a["dec_cross"]] == [(2, H, m, N)] * cfg.model.dec_layers
    assert [x.shape for x in a["dec_self"]] == [(2, H, m, m)] * cfg.model.dec_layers
    for maps in a.values():
        for x in maps:
            assert torch.allclose(x.sum(-1), torch.ones(x.shape[:-1]), atol=1e-5)


def test_paper_size_forward_and_parameter_counts():
    lc, pc = lite(), paper()
    lite_model, paper_model = PCM(lc.model), build_model("pcm", pc)
    n_lite, n_paper = count_parameters(lite_model), count_parameters(paper_model)
    print(f"\nparameters: lite PCM {n_lite:,}, paper PCM {n_paper:,}, "
          f"lite Wayformer {count_parameters(wayformer_lite(lc)):,}, "
          f"paper Wayformer {count_parameters(wayformer_lite(pc)):,}")
    assert n_paper > 10 * n_lite
    b = random_batch(pc.features, 1, torch.Generator().manual_seed(0))
    with torch.no_grad():
        out = paper_model.eval()(b)
    assert out["traj"].shape == (1, 6, 60, 5) and out["rollout"].shape == (1, 6, 60, 4)
    assert torch.isfinite(out["traj"]).all()


def test_build_model_names_and_switches():
    cfg = lite()
    for name, over in MODEL_VARIANTS.items():
        model = build_model(name, cfg)
        for k, v in over.items():
            assert getattr(model.cfg, k) == v
    wf = wayformer_lite(cfg.model)
    assert wf.decoder.ode is None and not wf.cfg.use_disentangle
    assert "traj_do" not in wf.train()(_batch(cfg, B=1))
    assert count_parameters(wf) < count_parameters(build_model("pcm", cfg))
    with pytest.raises(ValueError, match="unknown model name"):
        build_model("nope", cfg)
    with pytest.raises(ValueError, match="ModelConfig.k"):
        PCM(cfg.replace(k=2.0).model)


def test_decoder_cross_attention_is_not_uniform_at_init():
    """The modes' attention over the rows of C (Eq. 4) must be able to select latents: before the unit-scale
    latent init it stayed within ~2 % of uniform (mean |N A - 1| ~ 0.018), i.e. mean-pooling."""
    cfg = lite()
    model = PCM(cfg.model).eval()
    with torch.no_grad():
        a = model(_batch(cfg, B=4, seed=2), return_attn=True)["attn"]["dec_cross"]
    N = cfg.model.num_latents
    for x in a:
        assert float((x * N - 1).abs().mean()) > 0.1


def _turning(batch, omega: float, accel: float):
    """The batch with its targets' history headings turning at ``omega`` rad/s, accelerating at ``accel``."""
    from pcm_lite.data.batch import AGENT_FEATURES

    ch = {n: i for i, n in enumerate(AGENT_FEATURES)}
    H = batch.agents.shape[2]
    theta = omega * (torch.arange(H, dtype=torch.float32) - (H - 1)) * 0.1  # (H,) 0 at t_H
    a = batch.agents[:, 0]  # (B, H, F_A), a view
    a[..., ch["sin_theta"]], a[..., ch["cos_theta"]] = torch.sin(theta), torch.cos(theta)
    a[..., ch["ax"]], a[..., ch["ay"]] = accel * torch.cos(theta), accel * torch.sin(theta)
    return batch


def test_kinematic_ode_context_reaches_the_rollout_through_the_model():
    """ode_context="kinematic": the target's measured turning changes the rollout; neighbours do not."""
    losses = pytest.importorskip("pcm_lite.model.losses")
    cfg = lite().replace(ode_context="kinematic")
    model = PCM(cfg.model).train()
    b = _turning(_batch(cfg, B=4), 0.3, 1.0)
    out = model(b, generator=torch.Generator().manual_seed(0))
    loss, _ = losses.pcm_loss(out, b, cfg.model.lambda_do)
    loss.backward()
    assert model.decoder.ode.dynamics.mlp.weights[0].grad[:, 5:].abs().sum() > 0  # the context rows learn
    model.eval()
    b2 = _turning(_batch(cfg, B=4), 0.3, 1.0)
    b2.agents[:, 1:] = b2.agents[:, 1:].flip(2)  # neighbours changed, target's history kept
    with torch.no_grad():
        assert torch.allclose(model(b)["rollout"], model(b2)["rollout"], atol=1e-6)
        b3 = _turning(_batch(cfg, B=4), -0.3, -1.0)  # the same states, turning the other way
        assert (model(b)["rollout"] - model(b3)["rollout"]).abs().max() > 1e-3


def test_a_checkpoint_from_before_the_spline_head_loads_with_the_per_step_head(tmp_path):
    """A stored config without ``residual_basis`` predates it: its per-step head loads; a misfit is clear."""
    from pcm_lite.config import Config
    from pcm_lite.model.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
    from pcm_lite.model.decoder import SplineResidualHead

    cfg = lite()
    assert Config.from_dict(cfg.to_dict()) == cfg and cfg.model.residual_basis == "control"
    assert isinstance(build_model("pcm", cfg).decoder.head, SplineResidualHead)  # ControlResidualHead is one
    old = build_model("pcm", cfg.replace(residual_basis="per_step"))
    stored = cfg.to_dict()
    del stored["model"]["residual_basis"], stored["model"]["residual_basis_size"]
    save_checkpoint(tmp_path / "old.pt", state_dict=old.state_dict(), config=stored)
    model, got, _ = load_checkpoint(tmp_path / "old.pt")
    assert got.model.residual_basis == "per_step" and isinstance(model.decoder.head, torch.nn.Linear)
    b = _batch(cfg, B=2)
    with torch.no_grad():
        assert torch.equal(model(b)["traj"], old.eval()(b)["traj"])
    save_checkpoint(tmp_path / "misfit.pt", state_dict=old.state_dict(), config=cfg.to_dict())
    with pytest.raises(CheckpointError, match="do not fit"):
        load_checkpoint(tmp_path / "misfit.pt")
