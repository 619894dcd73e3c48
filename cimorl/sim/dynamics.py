"""The vehicles' motion model: the PD-stabilised double integrator of the paper's Appendix.

Below the envs: the scenario cores step their agents with it and the MAVLink vehicle simulator
flies its vehicles with it, so that simulated and "real" motion share one model.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

__all__ = ["PDDynamics"]


@dataclass(frozen=True)
class PDDynamics:
    """Double integrator stabilised by ``a = kp (u - p) - kd v`` (paper, Appendix), inside [-1, 1]^dim.

    Integrated with semi-implicit Euler at ``1 / dt`` Hz: ``v += a dt`` then ``p += v dt``. A
    position that leaves the box is clamped to the wall and the velocity component into the wall
    is zeroed (an inelastic wall), so the state never leaves [-1, 1]^dim.
    """

    kp: float = 7.0
    kd: float = 5.0
    dt: float = 0.05
    bound: float = 1.0

    def __post_init__(self) -> None:
        values = (self.kp, self.kd, self.dt, self.bound)
        if not all(math.isfinite(v) and v > 0 for v in values):
            raise ValueError(
                f"PDDynamics needs finite kp, kd, dt and bound > 0, got kp={self.kp}, "
                f"kd={self.kd}, dt={self.dt}, bound={self.bound}"
            )

    def __call__(
        self, pos: torch.Tensor, vel: torch.Tensor, ref: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """One step for position ``pos``, velocity ``vel`` and position reference ``ref`` [..., dim]."""
        acc = self.kp * (ref - pos) - self.kd * vel
        vel = vel + self.dt * acc
        new_pos = pos + self.dt * vel
        clamped = new_pos.clamp(-self.bound, self.bound)
        # zero the velocity where the wall stopped the motion
        vel = torch.where(clamped != new_pos, torch.zeros_like(vel), vel)
        return clamped, vel
