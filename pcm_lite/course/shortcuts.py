"""The package-calling "solution" of every exercise: what a check must refuse.

A learner can satisfy a check that compares with the package by calling the package. For each exercise
(notebook number, :func:`pcm_lite.course.hygiene.exercise_name`) :data:`SHORTCUTS` holds such a shortcut,
a replacement for the whole solution cell that calls the package's reference;
:func:`pcm_lite.course.grading.verify_exercises` runs it in place of the solution and requires the check
to fail on it (the checks run the learner's code inside :func:`pcm_lite.utils.forbid` of the reference).
:data:`NO_SHORTCUT` names the exercises that have no package function to call, with the reason.
:data:`REFERENCES` lists the package names whose source an exercise asks for: no ``show_source`` of them may
come before the exercise (:func:`pcm_lite.course.hygiene.leak_problems`).
"""

from __future__ import annotations

#: (notebook number, exercise name) -> a solution cell that only calls the package (must fail the check)
SHORTCUTS: dict[tuple[str, str], str] = {
    ("00", "displacement_errors"): """\
def displacement_errors(pred, gt):
    from pcm_lite.evaluation.metrics import compute_metrics
    p, g = torch.as_tensor(np.asarray(pred)), torch.as_tensor(np.asarray(gt))
    m = compute_metrics(p[None, None], torch.zeros(1, 1), g[None], torch.ones(1, len(g), dtype=torch.bool))
    return float(m["minADE6"][0]), float(m["minFDE6"][0])
""",
    ("01", "to_agent_frame"): """\
def to_agent_frame(points, origin, theta):
    c, s = np.cos(theta), np.sin(theta)
    inverse = {"origin": [0.0, 0.0], "theta": -theta}  # to_world with the inverse rotation
    return features.to_world(np.asarray(points, float) - np.asarray(origin, float), inverse)
""",
    ("01", "resample_polyline"): """\
def resample_polyline(points, L):
    return features.resample_polylines([np.asarray(points, float)], max_length=np.inf, num_points=L)[0][0]
""",
    ("02", "my_rk4_step"): """\
def my_rk4_step(f, s, dt):
    return rk4_step(f, s, dt)
""",
    ("02", "arc_exact"): """\
def arc_exact(s0, yaw_rate, t):
    w = torch.as_tensor(yaw_rate, dtype=s0.dtype)
    dt = float(t[1] - t[0])
    out = rollout(lambda s: bicycle_field(s, w, 0.0), s0, dt / 100, 100 * len(t), "rk4")
    return out[..., 99::100, :2]
""",
    ("02", "MyModeDynamics"): """\
class MyModeDynamics(ModeDynamics):
    pass
""",
    ("03", "MyMapEmbedding"): """\
class MyMapEmbedding(MapEmbedding):
    pass
""",
    ("04", "my_intervene"): """\
def my_intervene(z, k, generator):
    return disentangle.intervene(z, k, generator)
""",
    ("04", "my_l_do"): """\
def my_l_do(traj, traj_do, target_mask):
    return losses.intervention_loss(traj, traj_do, target_mask)
""",
    ("04", "TwoBranchEncoder"): """\
class TwoBranchEncoder(nn.Module):
    def __init__(self, cfg, history_steps):
        super().__init__()
        self.cfg, self.k = cfg, cfg.k
        self.embed = SceneEmbedding(cfg, history_steps)
        self.encoder = PerceiverEncoder(cfg)

    def forward(self, batch, generator):
        out = PCM.encode(self, batch, generator, intervene=True)
        return out["context"], out["context_do"]
""",
    ("05", "cross_attention_step"): """\
def cross_attention_step(layer, q, context):
    a, A = layer.cross(layer.norm_cross(q), context, None, True)
    return q + a, A
""",
    ("05", "MyCausalAttentionLayer"): """\
class MyCausalAttentionLayer(CausalAttentionLayer):
    pass
""",
    ("06", "my_bivariate_nll"): """\
def my_bivariate_nll(mu, log_sigma, rho, y):
    return losses.bivariate_nll(torch.cat([mu, log_sigma, rho[..., None]], -1), y)
""",
    ("06", "my_winner"): """\
def my_winner(traj, target, target_mask):
    return losses.winner_mode(traj, target, target_mask)
""",
    ("06", "my_cross_entropy"): """\
def my_cross_entropy(logits, winner):
    return F.cross_entropy(logits, winner)
""",
    ("06", "MyGMMLoss"): """\
class MyGMMLoss(nn.Module):
    def forward(self, traj, logits, target, target_mask):
        loss, parts = losses.gmm_loss(traj, logits, target, target_mask)
        return loss, parts["nll"], parts["ce"]
""",
    ("07", "training_step"): """\
def training_step(model, batch, optimizer, scheduler, lambda_do, grad_clip):
    from pcm_lite.training.loop import train_step
    loss_fn = lambda out, b: pcm_loss(out, b, lambda_do)  # noqa: E731
    return train_step(model, batch, optimizer, scheduler, loss_fn, grad_clip)
""",
    ("07", "onecycle_lr"): """\
def onecycle_lr(step, total_steps, max_lr):
    return float(schedule(total_steps, max_lr)[step])
""",
    ("08", "min_fde"): """\
def min_fde(traj, target, target_mask):
    return compute_metrics(traj, torch.zeros(traj.shape[:2]), target, target_mask)["minFDE6"]
""",
    ("08", "brier_min_fde"): """\
def brier_min_fde(traj, logits, target, target_mask):
    return compute_metrics(traj, logits, target, target_mask)["brier_minFDE"]
""",
    ("09", "seed_summary"): """\
def seed_summary(per_seed):
    common = set.intersection(*(set(v) for v in per_seed.values()))
    return {m: tuple(mean_std([per_seed[s][m] for s in per_seed])) for m in sorted(common)}
""",
    ("09", "best_row"): """\
def best_row(rows, metric):
    return min(rows, key=lambda r: r[metric])


def relative_improvement(best, other):
    return relative_margin(best, other)
""",
    ("10", "anchor_step"): """\
def anchor_step(current_time_index, length, history_steps=21, future_steps=60):
    fcfg = dataclasses.replace(cfg.features, history_steps=history_steps, future_steps=future_steps)
    car = Track("car", "VEHICLE", np.zeros((length, 2)), np.zeros(length), np.zeros((length, 2)),
                np.ones(length, dtype=bool), np.full(length, 4.5), np.full(length, 1.9))
    sc = Scenario("s", "s", length, {"car": car}, {}, current_time_index=current_time_index)
    _, skipped = features.target_selection(sc, fcfg)
    return None if skipped["ambiguous_anchor"] else features.choose_anchor(sc, fcfg)
""",
    ("10", "min_ade"): """\
def min_ade(traj, target, target_mask):
    return compute_metrics(traj, torch.zeros(traj.shape[:2]), target, target_mask)["minADE6"]
""",
}

#: exercises without a package function to call, and why
NO_SHORTCUT: dict[tuple[str, str], str] = {
    ("00", "usable_cores"): "how many cores to give set_threads; no package function computes it",
    ("02", "bounded_controls"): "the package bounds u inside ModeDynamics.forward, which takes the state",
    ("03", "masked_attention"): "it takes projected q, k, v; the package's attention takes tokens",
    ("03", "attention_macs"): "a cost formula; the check counts with torch's FlopCounterMode",
    ("05", "head_to_traj"): "the package does it inside CausalODEDecoder.forward, which takes the context",
}

#: (notebook number, exercise name) -> package names whose source is the exercise's answer
REFERENCES: dict[tuple[str, str], tuple[str, ...]] = {
    ("02", "my_rk4_step"): ("rk4_step",),
    ("02", "MyModeDynamics"): ("ModeDynamics.forward",),
    ("03", "MyMapEmbedding"): ("MapEmbedding",),
    ("04", "my_intervene"): ("intervene",),
    ("04", "my_l_do"): ("intervention_loss",),
    ("04", "TwoBranchEncoder"): ("encode",),
    ("05", "MyCausalAttentionLayer"): ("CausalAttentionLayer",),
    ("06", "my_winner"): ("winner_mode",),
    ("06", "MyGMMLoss"): ("gmm_loss",),
}
