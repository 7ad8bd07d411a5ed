"""The pose network: the paper's parameter counts, shapes, cyclic padding, config errors."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from mapkit.train.model import CyclicPad1d, ModelConfig, PoseNet, ResidualBlock

torch.set_num_threads(1)


def test_paper_resnet_parameter_count() -> None:
    # Keras: 652,946 = 651,538 trainable + 1,408 batch-norm moving mean/variance (704 channels x 2).
    net = PoseNet(ModelConfig.paper("resnet"))
    assert net.num_trainable_parameters() == 651_538
    bn_channels = sum(m.num_features for m in net.modules() if isinstance(m, torch.nn.BatchNorm1d))
    assert bn_channels == 704
    assert net.num_trainable_parameters() + 2 * bn_channels == 652_946


def test_paper_shallow_parameter_count() -> None:
    # No batch norm in the shallow model, so torch and Keras agree: 857,218.
    assert PoseNet(ModelConfig.paper("shallow")).num_trainable_parameters() == 857_218


def test_default_adds_validity_channel_weights_only() -> None:
    # The second input channel adds one 21-tap kernel per stem filter: 16 * 21 = 336.
    assert PoseNet().num_trainable_parameters() == 651_538 + 336


def test_paper_structure() -> None:
    net = PoseNet(ModelConfig.paper())
    from mapkit.train.model import ConvBlock

    assert sum(isinstance(m, ResidualBlock) for m in net.modules()) == 7
    assert sum(isinstance(m, ConvBlock) for m in net.modules()) == 3
    convs = [m for m in net.modules() if isinstance(m, torch.nn.Conv1d)]
    assert all(c.bias is None for c in convs)
    assert convs[0].kernel_size == (21,) and convs[1].kernel_size == (21,)
    assert {c.kernel_size for c in convs[2:]} == {(9,)}


@pytest.mark.parametrize("arch", ["resnet", "shallow"])
@pytest.mark.parametrize("beams", [360, 180, 720])
@pytest.mark.parametrize("outputs", [2, 4])
def test_forward_shapes(arch: str, beams: int, outputs: int) -> None:
    net = PoseNet(ModelConfig(arch=arch, beams=beams, outputs=outputs))  # type: ignore[arg-type]
    out = net(torch.randn(3, 2, beams))
    assert out.shape == (3, outputs)
    assert out.dtype == torch.float32


def test_feature_shapes() -> None:
    feats = PoseNet().eval().features(torch.randn(2, 2, 360))
    assert [tuple(f.shape) for f in feats] == [(2, 16, 360), (2, 16, 180), (2, 32, 90), (2, 64, 45)]


@pytest.mark.parametrize("arch", ["resnet", "shallow"])
def test_cyclic_padding_is_roll_equivariant(arch: str) -> None:
    torch.manual_seed(0)
    net = PoseNet(ModelConfig(arch=arch, beams=360)).eval()  # type: ignore[arg-type]
    x = torch.randn(2, 2, 360)
    k = 24  # divisible by 8: every stage's features roll by k / 2**stage
    with torch.no_grad():
        a = net.features(x)
        b = net.features(torch.roll(x, k, dims=-1))
    for stage, (fa, fb) in enumerate(zip(a, b, strict=True)):
        torch.testing.assert_close(fb, torch.roll(fa, k // 2**stage, dims=-1), atol=1e-5, rtol=1e-5)
    # An odd roll still holds before the first pooling.
    with torch.no_grad():
        c = net.features(torch.roll(x, 7, dims=-1))[0]
    torch.testing.assert_close(c, torch.roll(a[0], 7, dims=-1), atol=1e-5, rtol=1e-5)


def test_zero_padding_breaks_roll_equivariance() -> None:
    torch.manual_seed(0)
    net = PoseNet(ModelConfig(cyclic=False)).eval()
    x = torch.rand(1, 2, 360) + 0.5
    with torch.no_grad():
        a = net.features(x)[0]
        b = net.features(torch.roll(x, 5, dims=-1))[0]
    diff = (b - torch.roll(a, 5, dims=-1)).abs()
    assert diff.max() > 1e-3
    # ... but only near the seam: cells far from both ends still match.
    assert diff[..., 40:-40].max() < 1e-5


def test_cyclic_pad_values() -> None:
    x = torch.arange(6.0).reshape(1, 1, 6)
    assert CyclicPad1d(2)(x).flatten().tolist() == [4, 5, 0, 1, 2, 3, 4, 5, 0, 1]
    assert CyclicPad1d(2, cyclic=False)(x).flatten().tolist() == [0, 0, 0, 1, 2, 3, 4, 5, 0, 0]
    torch.testing.assert_close(CyclicPad1d(2)(x), torch.nn.functional.pad(x, (2, 2), mode="circular"))


def test_residual_projection_when_channels_change() -> None:
    block = ResidualBlock(8, 16, 9).eval()
    assert block(torch.randn(2, 8, 30)).shape == (2, 16, 30)
    assert not isinstance(block.shortcut, torch.nn.Identity)
    assert isinstance(ResidualBlock(8, 8, 9).shortcut, torch.nn.Identity)


@pytest.mark.parametrize(
    ("changes", "match"),
    [
        ({"arch": "vgg"}, "arch must be one of"),
        ({"beams": 0}, "beams must be a positive integer"),
        ({"in_channels": 0}, "in_channels"),
        ({"outputs": -1}, "outputs"),
        ({"kernel": 8}, "kernel must be odd"),
        ({"first_kernel": 20}, "first_kernel must be odd"),
        ({"filters": ()}, "at least one"),
        ({"filters": (16, 0)}, "filters must be a tuple"),
        ({"dense": [128]}, "dense must be a tuple"),
        ({"beams": 16}, "too short"),
        ({"beams": 4, "cyclic": False}, "too short"),
    ],
)
def test_bad_config_raises(changes: dict[str, object], match: str) -> None:
    cfg = dataclasses.replace(ModelConfig(), **changes)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=match):
        PoseNet(cfg)


def test_bad_input_shape_raises() -> None:
    net = PoseNet()
    with pytest.raises(ValueError, match=r"expects input \(N, 2, 360\)"):
        net(torch.zeros(1, 1, 360))
    with pytest.raises(ValueError, match="expects input"):
        net(torch.zeros(1, 2, 180))


def test_backward_runs() -> None:
    net = PoseNet(ModelConfig(beams=64, filters=(8, 16), dense=(32,)))
    loss = net(torch.randn(4, 2, 64)).pow(2).mean()
    loss.backward()
    assert all(p.grad is not None for p in net.parameters())
