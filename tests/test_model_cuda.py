"""Training and fusion on CUDA (skipped without a GPU; `occmodel bench gpu` runs it and fails on skips)."""

from __future__ import annotations

import pytest
import torch

pytestmark = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")

from conftest import TINY  # noqa: E402


def test_training_with_image_features_runs_on_cuda(small_dataset, tmp_path):
    from occmodel.model.network import ModelConfig
    from occmodel.model.train import TrainConfig, train

    s = train(TrainConfig(data=small_dataset, out=tmp_path / "m.safetensors", epochs=1, batch_size=2, device="cuda",
                          model=ModelConfig(image_features=True, **TINY), progress=False, workers=1))
    assert s["epochs_done"] == 1 and s["fp32_precision"] == "tf32" and s["final_loss"] == s["final_loss"]


def test_collectives_get_tensors_on_the_gpu():
    from occmodel.model.train import Dist, _all_reduce

    out = _all_reduce(torch.tensor([1, 2]), Dist(device=torch.device("cuda", 0)))
    assert out.device.type == "cuda"


def test_image_features_on_cuda_equal_cpu(small_dataset):
    from occmodel.data.nuscenes import NuScenes
    from occmodel.model.fusion import TinyImageEncoder, fuse

    ds = NuScenes(small_dataset)
    frame = ds.frame(ds.sample_tokens(ds.scenes[0].token)[0])
    torch.manual_seed(0)
    enc = TinyImageEncoder()
    a = fuse(frame, enc)
    b = fuse(frame, enc.cuda())
    torch.testing.assert_close(torch.from_numpy(b.feats), torch.from_numpy(a.feats), atol=1e-3, rtol=1e-3)
