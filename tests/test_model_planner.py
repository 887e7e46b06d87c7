"""TorchPlanner: the d3moe_logs Planner protocol over a checkpoint."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from d3moe_logs.errors import ConfigError  # noqa: E402
from d3moe_logs.planner_api import Planner, PlannerBatch, PlannerOutput  # noqa: E402
from d3moe_model.checkpoint import save_checkpoint  # noqa: E402
from d3moe_model.config import get_preset  # noqa: E402
from d3moe_model.planner import TorchPlanner  # noqa: E402
from d3moe_model.testing import random_inputs, random_model  # noqa: E402

pytestmark = pytest.mark.usefixtures("one_cpu_thread")  # conftest.py


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    model = random_model(get_preset("tiny"), seed=2)
    return save_checkpoint(tmp_path_factory.mktemp("planner") / "ckpt", model, routing=None)


def _batch(planner: TorchPlanner, b: int = 2, seed: int = 0) -> PlannerBatch:
    images, ego, cmd = random_inputs(planner.model.config, b, seed=seed)
    return PlannerBatch(
        images={cam: images[:, i].numpy() for i, cam in enumerate(planner.cameras)},
        ego_history=ego.numpy(),
        command=cmd.numpy(),
    )


def test_torch_planner_satisfies_the_planner_protocol(checkpoint: Path) -> None:
    planner = TorchPlanner.from_checkpoint(checkpoint)
    assert isinstance(planner, Planner)
    assert planner.cameras == ("CAM_F0",) and planner.image_hw == (128, 256)
    out = planner.plan(_batch(planner))
    assert isinstance(out, PlannerOutput)
    assert out.poses.shape == (2, 3, 8, 3) and out.poses.dtype == np.float64
    assert out.lateral_probs.shape == (2, 3, 5) and out.longitudinal_probs.shape == (2, 3, 3)
    assert out.lateral_expert.shape == (2, 3) and out.lateral_expert.dtype == np.int64
    assert np.allclose(out.lateral_probs.sum(-1), 1.0, atol=1e-5)
    assert np.array_equal(out.lateral_expert, out.lateral_probs.argmax(-1))
    assert np.all(np.abs(out.poses[..., 2]) <= np.pi)


def test_plan_is_seeded_and_steps_change_the_result(checkpoint: Path) -> None:
    planner = TorchPlanner.from_checkpoint(checkpoint)
    batch = _batch(planner)
    a = planner.plan(batch, steps=2, seed=5)
    b = planner.plan(batch, steps=2, seed=5)
    c = planner.plan(batch, steps=2, seed=6)
    d = planner.plan(batch, steps=3, seed=5)
    assert np.array_equal(a.poses, b.poses)
    assert not np.allclose(a.poses, c.poses)
    assert not np.allclose(a.poses, d.poses)
    planner.plan(batch, seed=None)  # unseeded works


def test_plan_dispatch_modes_and_forced_experts_agree(checkpoint: Path) -> None:
    grouped = TorchPlanner.from_checkpoint(checkpoint, dispatch="grouped")
    dense = TorchPlanner.from_checkpoint(checkpoint, dispatch="dense")
    batch = _batch(grouped, 3, seed=1)
    assert np.allclose(grouped.plan(batch).poses, dense.plan(batch).poses, atol=1e-4)
    forced = grouped.plan(batch, force_experts=(0, 2))
    assert (forced.lateral_expert == 0).all() and (forced.longitudinal_expert == 2).all()
    with pytest.raises(ConfigError):
        TorchPlanner.from_checkpoint(checkpoint, dispatch="sparse")


def test_plan_rejects_inputs_that_do_not_fit(checkpoint: Path) -> None:
    planner = TorchPlanner.from_checkpoint(checkpoint)
    batch = _batch(planner)
    with pytest.raises(ConfigError, match="CAM_F0"):
        planner.plan(PlannerBatch(images={}, ego_history=batch.ego_history, command=batch.command))
    small = {"CAM_F0": batch.images["CAM_F0"][:, :64]}
    with pytest.raises(ConfigError, match="expected"):
        planner.plan(PlannerBatch(images=small, ego_history=batch.ego_history, command=batch.command))
