"""The ``Batch`` contract between the data layer and the model (shapes in the docstring of :class:`Batch`).

B batch, A agents (index 0 is the target), P polylines, T_H = 21 past steps, T = 60 future steps.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields

import torch

#: Per-step agent feature channels of ``Batch.agents[..., :]`` (agent-centric frame of the target at t_H).
AGENT_FEATURES: tuple[str, ...] = (
    "x", "y", "sin_theta", "cos_theta", "vx", "vy", "ax", "ay", "length", "width",
    "is_vehicle", "is_pedestrian", "is_cyclist", "is_other",
    "is_target", "is_ego", "time",
)
#: Map point channels of ``Batch.map[..., :]``: position, unit direction to the next point, type one-hot.
MAP_TYPES: tuple[str, ...] = (
    "lane", "bike_lane", "line_white", "line_yellow", "road_edge", "crosswalk", "driveway", "speed_bump",
    "other",
)
MAP_FEATURES: tuple[str, ...] = ("x", "y", "dir_x", "dir_y") + tuple(f"is_{t}" for t in MAP_TYPES)

F_A: int = len(AGENT_FEATURES)  #: agent feature size (17)
F_M: int = len(MAP_FEATURES)  #: map point feature size (13)


@dataclass
class Batch:
    """A collated batch of agent-centric samples.

    ========== ================= =====================================================================
    field       shape             meaning
    ========== ================= =====================================================================
    agents      (B, A, 21, F_A)   target (index 0) and neighbour histories, channels :data:`AGENT_FEATURES`
    agents_mask (B, A, 21) bool   valid steps
    map         (B, P, L, F_M)    nearest P polylines, L points each, channels :data:`MAP_FEATURES`
    map_mask    (B, P, L) bool    valid points
    state0      (B, 4)            s(t_H) = (x, y, theta, v) of the target in its own frame: (0, 0, 0, v)
    target      (B, 60, 2)        future positions in the target's frame
    target_mask (B, 60) bool      valid future steps
    meta        list[dict]        per sample: scenario_id, track_id, dataset, city, source
    map_half_w. (B, P) or None    ``map_half_width``: half lane width (m) per polyline, 0 where the file
                                  gives none; read by the off-road metric only, never a model input
    ========== ================= =====================================================================
    """

    agents: torch.Tensor
    agents_mask: torch.Tensor
    map: torch.Tensor
    map_mask: torch.Tensor
    state0: torch.Tensor
    target: torch.Tensor
    target_mask: torch.Tensor
    meta: list[dict] = field(default_factory=list)
    map_half_width: torch.Tensor | None = None

    def to(self, device: torch.device | str) -> Batch:
        """Return a copy with every tensor on ``device``."""
        kw = {f.name: getattr(self, f.name) for f in fields(self)}
        for k, v in kw.items():
            if torch.is_tensor(v):
                kw[k] = v.to(device)
        return Batch(**kw)

    def __len__(self) -> int:
        """Number of samples B."""
        return int(self.state0.shape[0])
