"""The torch Dataset bridge, collation, normalisation fit and the trajectory representation."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from d3moe_logs.errors import SourceError  # noqa: E402
from d3moe_logs.kinematics import trajectory_features  # noqa: E402
from d3moe_model.config import get_preset  # noqa: E402
from d3moe_model.data import KeyframeDataset, KeyframeSource, collate_keyframes, fit_arrays  # noqa: E402
from d3moe_model.network import D3MoE  # noqa: E402
from d3moe_model.normalization import Normalization, poses_to_increments_np  # noqa: E402
from d3moe_model.synthetic import SyntheticKeyframeSource  # noqa: E402

pytestmark = pytest.mark.usefixtures("one_cpu_thread")  # conftest.py


class ListSource:
    """A bare KeyframeSource: a list of sample dicts, no fast path."""

    def __init__(self, samples: list[dict[str, Any]]) -> None:
        self.samples = samples

    def __len__(self) -> int:
        return len(self.samples)

    def sample(self, i: int) -> dict[str, Any]:
        return self.samples[i]


def test_synthetic_source_satisfies_the_protocol_and_its_fast_path_agrees() -> None:
    src = SyntheticKeyframeSource(5, image_hw=(64, 128), seed=3, invalid_fraction=0.5)
    assert isinstance(src, KeyframeSource)
    slow = fit_arrays(ListSource([src.sample(i) for i in range(len(src))]))
    fast = fit_arrays(src)
    for key in ("ego_history", "targets", "target_valid"):
        assert np.array_equal(slow[key], fast[key]), key
    assert not fast["target_valid"].all()  # invalid_fraction took effect


def test_synthetic_styles_are_ordered_fast_to_slow() -> None:
    src = SyntheticKeyframeSource(8, seed=0)
    speed = trajectory_features(fit_arrays(src)["targets"])[..., 2]  # (8, 3) mean speed
    assert np.all(speed[:, 0] > speed[:, 1]) and np.all(speed[:, 1] > speed[:, 2])


def test_dataset_stacks_cameras_in_model_order_and_resizes() -> None:
    cfg = get_preset("tiny", camera_mode="stitched", image_hw=(64, 96))
    src = SyntheticKeyframeSource(3, image_hw=(128, 192), camera_mode="stitched")
    ds = KeyframeDataset(src, cameras=cfg.cameras, image_hw=cfg.image_hw)
    item = ds[0]
    assert item["images"].shape == (3, 64, 96, 3) and item["images"].dtype == torch.uint8
    batch = collate_keyframes([ds[i] for i in range(3)])
    assert batch.images.shape == (3, 3, 64, 96, 3)
    assert batch.ego_history.shape == (3, 4, 7) and batch.command.shape == (3, 4)
    assert batch.targets.shape == (3, 3, 8, 3) and batch.target_valid.dtype == torch.bool
    assert len(batch) == 3


def test_dataset_reports_missing_cameras_and_bad_shapes() -> None:
    src = SyntheticKeyframeSource(1, image_hw=(64, 128))
    with pytest.raises(SourceError, match="CAM_L0"):
        KeyframeDataset(src, cameras=("CAM_L0",), image_hw=(64, 128))[0]
    bad = dict(src.sample(0))
    bad["targets"] = np.zeros((3, 7, 3), dtype=np.float32)
    with pytest.raises(SourceError, match="targets"):
        KeyframeDataset(ListSource([bad]), cameras=("CAM_F0",), image_hw=(64, 128))[0]


def test_trajectory_representation_round_trips_through_increments() -> None:
    src = SyntheticKeyframeSource(6, seed=2)
    arrays = fit_arrays(src)
    norm = Normalization.fit(arrays["ego_history"], arrays["targets"], arrays["target_valid"])
    assert Normalization.from_dict(norm.to_dict()) == norm
    model = D3MoE(get_preset("tiny"), norm)
    poses = torch.as_tensor(arrays["targets"].reshape(-1, 8, 3))
    x0 = model.normalize_poses(poses)  # (R, 8, 3)
    # Normalised increments are O(1) per channel over the training set.
    assert x0.abs().mean() < 3.0
    assert torch.allclose(model.reassemble(x0), poses, atol=1e-4)
    inc = poses_to_increments_np(arrays["targets"])
    assert np.allclose(np.cumsum(inc, axis=-2), arrays["targets"], atol=1e-5)


def test_normalization_floors_keep_constant_channels_finite() -> None:
    targets = np.zeros((4, 3, 8, 3))
    targets[..., 0] = np.arange(1, 9) * 2.0  # straight at 4 m/s: dy, dtheta never vary
    norm = Normalization.fit(np.zeros((4, 4, 7)), targets, np.ones((4, 3), dtype=bool))
    assert norm.step_std[1] > 0 and norm.step_std[2] > 0 and min(norm.ego_std) > 0
    with pytest.raises(ValueError, match="empty"):
        Normalization.fit(np.zeros((4, 4, 7)), targets, np.zeros((4, 3), dtype=bool))
