"""Anchors and targets: which (track, anchor step) pairs of a scenario become samples.

The rules (and why) are in the docstring of :mod:`pcm_lite.data.features`, which re-exports every public name
here: :func:`choose_anchor` (the first anchor t_H of a file), :func:`anchor_steps` (a window every
``FeatureConfig.anchor_stride`` steps in long files without ``tracks_to_predict``) and
:func:`target_selection` (``tracks_to_predict``, else ``FeatureConfig.target_rule``). Skip reasons are the
keys of :data:`pcm_lite.data.features.SKIP_REASONS`.
"""

from __future__ import annotations

from collections import Counter

import numpy as np

from pcm_lite.config import FeatureConfig
from pcm_lite.data.scenario import Scenario

__all__ = ["TARGET_RULES", "TooManyTargetsError", "anchor_steps", "candidate_targets", "choose_anchor",
           "target_selection"]


class TooManyTargetsError(ValueError):
    """A file whose chosen (track, window) pairs exceed ``max_targets`` (a dataset passes
    ``ReadLimits.max_samples_per_file``): raised before any sample is built, so that a small file (tracks
    sharing one long state) cannot make the dataset build gigabytes of samples."""

    reason = "too_many_samples"

def choose_anchor(scenario: Scenario, cfg: FeatureConfig) -> int:
    """The anchor step t_H: ``current_time_index`` if it leaves T_H - 1 earlier steps, else T_H - 1 (= 20).

    A file without ``current_time_index`` that is shorter than T_H + T steps gets T_H - 1 here too, but
    :func:`target_selection` skips its targets as ``ambiguous_anchor``. Used in
    ``notebooks/10_your_own_data.ipynb``, whose exercise 1 re-derives both rules (``anchor_step``).
    """
    need = cfg.history_steps - 1
    cti = scenario.current_time_index
    if cti is not None and cti >= need:
        return int(cti)
    return need


#: the values of ``FeatureConfig.target_rule``
TARGET_RULES: tuple[str, ...] = ("benchmark", "all")


def anchor_steps(scenario: Scenario, cfg: FeatureConfig) -> list[int]:
    """Every anchor t_H of a file (module docstring, *Windows*): ``[choose_anchor]`` for a file that lists
    ``tracks_to_predict`` or when ``cfg.anchor_stride`` is 0, else that anchor and every ``anchor_stride``
    steps after it that leaves T future steps in the file (at least the first anchor)."""
    first = choose_anchor(scenario, cfg)
    stride = int(cfg.anchor_stride)
    if stride < 0:
        raise ValueError(f"FeatureConfig.anchor_stride must be >= 0 (0: one window per file), got {stride}")
    if stride == 0 or scenario.tracks_to_predict:
        return [first]
    last = scenario.length - 1 - cfg.future_steps  # the latest anchor with a full future in the file
    return list(range(first, last + 1, stride)) or [first]


def target_selection(scenario: Scenario, cfg: FeatureConfig, *,
                     max_targets: int | None = None) -> tuple[list[tuple[str, int]], Counter]:
    """Targets that can give a sample, as ``(track_id, anchor)``, and a ``Counter`` of the skipped ones.

    Candidates are ``scenario.tracks_to_predict`` filtered to ``cfg.predict_types`` (at the file's anchor) or,
    when the file lists none, the tracks of those types that ``cfg.target_rule`` accepts at each anchor of
    :func:`anchor_steps` (module docstring). Targets come in anchor order, then in the file's track order.
    ``max_targets``: raise :class:`TooManyTargetsError` as soon as more targets than that are chosen (the
    selection stops there: its cost is bounded too).
    """
    if cfg.target_rule not in TARGET_RULES:
        raise ValueError(f"FeatureConfig.target_rule must be one of {TARGET_RULES}, got {cfg.target_rule!r}")
    skipped: Counter = Counter()
    listed = bool(scenario.tracks_to_predict)
    if listed:
        cands = []
        for tid in scenario.tracks_to_predict:
            tr = scenario.tracks.get(str(tid))
            if tr is None:
                skipped["unknown_track"] += 1
            elif tr.type not in cfg.predict_types:
                skipped["not_predict_type"] += 1
            else:
                cands.append(str(tid))
    else:
        cands = [tid for tid, tr in scenario.tracks.items() if tr.type in cfg.predict_types]
    if scenario.current_time_index is None and scenario.length < cfg.history_steps + cfg.future_steps:
        skipped["ambiguous_anchor"] += len(cands)
        return [], skipped
    benchmark = cfg.target_rule == "benchmark" and not listed
    targets: list[tuple[str, int]] = []
    anchors = anchor_steps(scenario, cfg)
    check = max_targets is not None and len(anchors) * len(cands) > max_targets  # else it cannot be reached
    for anchor in anchors:
        for tid in cands:
            tr = scenario.tracks[tid]
            reason = _target_problem(tr.valid, anchor, cfg)
            if not reason and benchmark:
                reason = _benchmark_problem(tr.position, tr.valid, anchor, cfg)
            if reason:
                skipped[reason] += 1
            else:
                targets.append((tid, anchor))
        if check and len(targets) > max_targets:
            src = scenario.source or f"scenario {scenario.id[:60]!r}"
            raise TooManyTargetsError(
                f"{src}: more than {max_targets} samples (ReadLimits.max_samples_per_file) among its "
                f"{len(anchors)} windows x {len(cands)} candidate tracks = {len(anchors) * len(cands)} "
                "(track, window) pairs: refused before building them")
    return targets, skipped


def _benchmark_problem(position: np.ndarray, valid: np.ndarray, anchor: int, cfg: FeatureConfig) -> str:
    """'' if a track valid at ``anchor`` is a benchmark-style target there, else the skip reason."""
    end = anchor + cfg.future_steps
    if end >= len(valid) or not valid[anchor + 1 : end + 1].all():
        return "partial_future"
    if float(np.hypot(*(position[end, :2] - position[anchor, :2]))) < cfg.min_target_motion:
        return "stationary_target"
    return ""


def candidate_targets(scenario: Scenario, cfg: FeatureConfig) -> list[tuple[str, int]]:
    """``(track_id, anchor)`` of every agent that gives a sample (:func:`target_selection` counts skips)."""
    return target_selection(scenario, cfg)[0]


def _target_problem(valid: np.ndarray, anchor: int, cfg: FeatureConfig) -> str:
    """'' if a track with this valid mask can be a target at ``anchor``, else the skip reason."""
    if not (0 <= anchor < len(valid)) or not valid[anchor]:
        return "missing_anchor"
    if int(valid[anchor + 1 : anchor + 1 + cfg.future_steps].sum()) < cfg.min_future_steps:
        return "short_future"
    return ""
