"""MotionCNN: output shapes for the paper's backbones, any timm name, local weights
(loaded by motioncnn_model.checkpoint, never by the constructor)."""

from __future__ import annotations

from pathlib import Path

import pytest

torch = pytest.importorskip("torch")

from motioncnn_model.checkpoint import load_weights  # noqa: E402
from motioncnn_model.model import (  # noqa: E402
    MotionCNN,
    import_timm,
    resolve_backbone,
)


@pytest.mark.parametrize("backbone", ["resnet18", "test_resnet"])
def test_output_shapes(backbone: str) -> None:
    torch.manual_seed(0)
    model = MotionCNN(backbone, in_channels=25).eval()
    with torch.no_grad():
        logits, traj = model(torch.rand(2, 25, 224, 224))
    assert logits.shape == (2, 6)
    assert traj.shape == (2, 6, 80, 2)
    assert model.config == {"backbone": backbone, "in_channels": 25, "n_modes": 6, "n_steps": 80}
    # one linear layer on the pooled features
    assert isinstance(model.head, torch.nn.Linear)
    assert model.head.out_features == 6 + 6 * 80 * 2


@pytest.mark.slow
def test_xception71_forward() -> None:
    timm = import_timm()
    assert "xception71.tf_in1k" in timm.list_pretrained("xception71*")
    model = MotionCNN("xception71", in_channels=25).eval()
    assert model.backbone.num_features == 2048
    with torch.no_grad():
        logits, traj = model(torch.rand(1, 25, 224, 224))
    assert logits.shape == (1, 6) and traj.shape == (1, 6, 80, 2)
    assert torch.isfinite(traj).all()


def test_other_sizes_and_names() -> None:
    model = MotionCNN("test_resnet.r160_in1k", in_channels=3, n_modes=3, n_steps=16)
    logits, traj = model(torch.rand(2, 3, 64, 64))
    assert logits.shape == (2, 3) and traj.shape == (2, 3, 16, 2)
    with pytest.raises(ValueError, match="unknown timm backbone"):
        resolve_backbone("resnet_does_not_exist")


@pytest.mark.parametrize(("typo", "meant"), [("resnet81", "resnet18"), ("xeption71", "xception71")])
def test_a_misspelt_backbone_names_the_close_matches(typo: str, meant: str) -> None:
    with pytest.raises(ValueError, match=rf"did you mean .*\b{meant}\b"):
        resolve_backbone(typo)


def test_local_backbone_weights_are_adapted(tmp_path: Path) -> None:
    timm = import_timm()
    torch.manual_seed(1)
    imagenet_like = timm.create_model("resnet18", pretrained=False)  # 3 channels, 1000 classes
    path = tmp_path / "resnet18.pth"
    torch.save(imagenet_like.state_dict(), path)
    torch.manual_seed(3)
    model = load_weights(MotionCNN("resnet18", in_channels=25), path)
    after_loading = torch.rand(4)
    torch.manual_seed(3)
    MotionCNN("resnet18", in_channels=25)
    assert torch.equal(torch.rand(4), after_loading)  # loading draws no random numbers
    src = imagenet_like.state_dict()
    got = model.backbone.state_dict()
    assert torch.equal(got["layer3.1.conv2.weight"], src["layer3.1.conv2.weight"])
    assert "fc.weight" not in got
    expect = timm.models.adapt_input_conv(25, src["conv1.weight"])
    assert got["conv1.weight"].shape == (64, 25, 7, 7)
    torch.testing.assert_close(got["conv1.weight"], expect)


def test_full_model_weights_round_trip(tmp_path: Path) -> None:
    torch.manual_seed(2)
    model = MotionCNN("test_resnet", in_channels=25).eval()
    path = tmp_path / "motioncnn.pt"
    torch.save(model.state_dict(), path)
    again = load_weights(MotionCNN("test_resnet", in_channels=25), path).eval()
    x = torch.rand(2, 25, 64, 64)
    with torch.no_grad():
        a, b = model(x), again(x)
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])
    with pytest.raises(FileNotFoundError, match="weights file not found"):
        load_weights(MotionCNN("test_resnet", in_channels=25), tmp_path / "missing.pt")


def test_no_weights_keep_the_random_initialisation() -> None:
    torch.manual_seed(4)
    model = MotionCNN("test_resnet", in_channels=25)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    assert load_weights(model) is model
    assert all(torch.equal(v, before[k]) for k, v in model.state_dict().items())
