"""``TorchPlanner``: the trained network behind ``d3moe_logs.planner_api.Planner``.

planner = TorchPlanner.from_checkpoint("runs/tiny/best", device="cpu")
out = planner.plan(batch, steps=2, seed=0)          # PlannerOutput, (B, 3, 8, 3) poses
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from d3moe_logs.errors import ConfigError
from d3moe_logs.planner_api import EGO_HISTORY_DIM, PlannerBatch, PlannerOutput
from d3moe_model.checkpoint import CheckpointHeader, load_checkpoint
from d3moe_model.diffusion import GaussianDiffusion
from d3moe_model.inference import generate
from d3moe_model.network import DISPATCH_MODES, D3MoE


class TorchPlanner:
    """A D3-MoE network, its diffusion schedule and a device: PlannerBatch in, PlannerOutput out."""

    def __init__(
        self,
        model: D3MoE,
        *,
        device: str | torch.device = "cpu",
        dispatch: str = "grouped",
        header: CheckpointHeader | None = None,
    ) -> None:
        if dispatch not in DISPATCH_MODES:
            raise ConfigError(f"dispatch must be one of {DISPATCH_MODES}, got {dispatch!r}")
        self.device = torch.device(device)
        self.model = model.to(self.device).eval()
        self.diffusion = GaussianDiffusion.from_config(model.config)
        self.dispatch = dispatch
        self.header = header

    @classmethod
    def from_checkpoint(
        cls, path: str | Path, *, device: str | torch.device = "cpu", dispatch: str = "grouped"
    ) -> TorchPlanner:
        model, header = load_checkpoint(path, device=device)
        return cls(model, device=device, dispatch=dispatch, header=header)

    @property
    def cameras(self) -> tuple[str, ...]:
        return self.model.config.cameras

    @property
    def image_hw(self) -> tuple[int, int]:
        return self.model.config.image_hw

    def _inputs(self, batch: PlannerBatch) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        b = len(batch)
        h, w = self.image_hw
        stack = []
        for cam in self.cameras:
            if cam not in batch.images:
                raise ConfigError(f"planner needs camera {cam}; the batch has {sorted(batch.images)}")
            img = np.asarray(batch.images[cam])
            if img.shape != (b, h, w, 3) or img.dtype != np.uint8:
                raise ConfigError(
                    f"camera {cam}: expected ({b}, {h}, {w}, 3) uint8, got {img.shape} {img.dtype}"
                )
            stack.append(torch.from_numpy(np.ascontiguousarray(img)))
        images = torch.stack(stack, dim=1).to(self.device)  # (B, ncam, H, W, 3)
        if batch.ego_history.shape != (b, 4, EGO_HISTORY_DIM) or batch.command.shape != (b, 4):
            raise ConfigError(
                f"ego_history {batch.ego_history.shape} / command {batch.command.shape} do not fit batch size {b}"
            )
        ego = torch.as_tensor(np.asarray(batch.ego_history, dtype=np.float32), device=self.device)
        cmd = torch.as_tensor(np.asarray(batch.command, dtype=np.float32), device=self.device)
        return images, ego, cmd

    @torch.inference_mode()
    def plan(
        self,
        batch: PlannerBatch,
        *,
        steps: int = 2,
        seed: int | None = 0,
        force_experts: tuple[int, int] | None = None,
    ) -> PlannerOutput:
        images, ego, cmd = self._inputs(batch)
        gen = torch.Generator()
        if seed is None:
            gen.seed()
        else:
            gen.manual_seed(seed)
        g = generate(
            self.model,
            self.diffusion,
            images,
            ego,
            cmd,
            steps=steps,
            generator=gen,
            force_experts=force_experts,
            dispatch=self.dispatch,
        )
        return PlannerOutput(
            poses=g.poses.double().cpu().numpy(),
            lateral_probs=g.lateral_probs.float().cpu().numpy(),
            longitudinal_probs=g.longitudinal_probs.float().cpu().numpy(),
            lateral_expert=g.lateral_expert.cpu().numpy().astype(np.int64),
            longitudinal_expert=g.longitudinal_expert.cpu().numpy().astype(np.int64),
        )

    # --- what replay records about the planner ---------------------------------------------------------

    def replay_metadata(self) -> dict[str, str]:
        """Facts for the ``d3moe.replay`` metadata record: preset, checkpoint hash, dispatch."""
        h = self.header
        return {
            "preset": self.model.config.name,
            "checkpoint_sha256": "" if h is None else h.weights_sha256,
            "dispatch": self.dispatch,
            "image_hw": f"{self.image_hw[0]}x{self.image_hw[1]}",
            "cameras": ",".join(self.cameras),
        }

    def label_experts(self, style_poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(3,) lateral and (3,) longitudinal kinematic labels of a keyframe's style-pool trajectories (3, 8, 3)
        under this checkpoint's routing statistics: the experts the router should choose."""
        if self.header is None or self.header.routing is None:
            raise ConfigError("this planner has no routing statistics (not loaded from a checkpoint)")
        lat, lon = self.header.routing.hard_labels(np.asarray(style_poses, dtype=np.float64))
        return np.asarray(lat, dtype=np.int64), np.asarray(lon, dtype=np.int64)
