"""Golden values: the tiny preset's outputs on CPU, pinned (lerobot's backward-compatibility test habit).

The network is filled with seeded numpy weights (d3moe_model.testing.fill_parameters, independent of torch's
initialisers) and fed seeded numpy inputs; the test pins the router probabilities, the chosen experts, the
one-step x0 prediction, the 2-step DDIM trajectories and the training loss. A change that moves them is a
change to what a checkpoint computes: if it is intended, regenerate and say so in the commit:

    python tests/test_model_golden.py --regenerate

(writes tests/golden/tiny_outputs.json; run on CPU, float32).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from d3moe_model.config import get_preset  # noqa: E402
from d3moe_model.diffusion import GaussianDiffusion  # noqa: E402
from d3moe_model.inference import generate  # noqa: E402
from d3moe_model.routing import fit_routing  # noqa: E402
from d3moe_model.testing import random_inputs, random_model  # noqa: E402
from d3moe_model.train import TrainStep, soft_label_tensors  # noqa: E402

pytestmark = pytest.mark.usefixtures("one_cpu_thread")  # conftest.py


GOLDEN = Path(__file__).parent / "golden" / "tiny_outputs.json"
ATOL = 2e-4


def _targets(rng: np.random.Generator, n: int) -> np.ndarray:
    inc = np.stack(
        [rng.normal(3.5, 1.0, (n, 8)), rng.normal(0.0, 0.2, (n, 8)), rng.normal(0.0, 0.03, (n, 8))], axis=-1
    )
    return np.cumsum(inc, axis=1).reshape(-1, 3, 8, 3).astype(np.float32)


def compute() -> dict[str, Any]:
    cfg = get_preset("tiny")
    model = random_model(cfg, seed=0)
    images, ego, cmd = random_inputs(cfg, 2, seed=0)
    diffusion = GaussianDiffusion.from_config(cfg)
    rng = np.random.default_rng(0)
    targets = torch.from_numpy(_targets(rng, 6))  # (2, 3, 8, 3)
    routing = fit_routing(_targets(rng, 60), np.ones((20, 3), dtype=bool), seed=0)
    with torch.no_grad():
        g = generate(model, diffusion, images, ego, cmd, steps=2, generator=torch.Generator().manual_seed(0))
        scene = model.encode_scene(images)
        state = model.encode_state(scene, ego, cmd)
        x_t = torch.from_numpy(rng.standard_normal((6, 8, 3)).astype(np.float32))
        t = torch.tensor([999, 750, 500, 250, 100, 0])
        idx = torch.tensor([0, 1, 2, 3, 4, 2])
        x0 = model.denoise(x_t, t, state, model.memory(scene), idx, idx % 3).x0
        valid = torch.ones(2, 3, dtype=torch.bool)
        rows, lat_soft, lon_soft = soft_label_tensors(routing, targets, valid, torch.device("cpu"))
        noise = torch.from_numpy(rng.standard_normal((6, 8, 3)).astype(np.float32))
        loss = TrainStep(model, diffusion)(
            images, ego, cmd, rows, valid.reshape(-1), lat_soft, lon_soft, t, noise
        )
    return {
        "poses": g.poses.numpy().round(5).tolist(),
        "lateral_probs": g.lateral_probs.numpy().round(6).tolist(),
        "longitudinal_probs": g.longitudinal_probs.numpy().round(6).tolist(),
        "lateral_expert": g.lateral_expert.tolist(),
        "longitudinal_expert": g.longitudinal_expert.tolist(),
        "x0": x0.numpy().round(6).tolist(),
        "loss": loss.numpy().round(6).tolist(),
        "parameters": model.parameter_counts(),
    }


def test_tiny_preset_matches_its_golden_outputs() -> None:
    expected = json.loads(GOLDEN.read_text())
    got = compute()
    assert got["parameters"] == expected["parameters"]
    assert got["lateral_expert"] == expected["lateral_expert"]
    assert got["longitudinal_expert"] == expected["longitudinal_expert"]
    for key in ("lateral_probs", "longitudinal_probs", "x0", "loss", "poses"):
        a, b = np.asarray(got[key]), np.asarray(expected[key])
        assert a.shape == b.shape, key
        assert np.allclose(a, b, atol=ATOL, rtol=1e-4), (key, float(np.abs(a - b).max()))


if __name__ == "__main__":
    if "--regenerate" not in sys.argv:
        raise SystemExit(__doc__)
    torch.set_num_threads(1)
    GOLDEN.parent.mkdir(parents=True, exist_ok=True)
    GOLDEN.write_text(json.dumps(compute(), indent=1) + "\n")
