"""ConvEncoder / SpatialSoftmax / ImageStateMLP: the spatial-softmax oracle, shapes over leading dims, the batched
call equal to the per-image loop, gradients, and the errors on bad input."""

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from rlblocks.modules.conv_encoder import ConvEncoder, ImageStateMLP, RandomShift, SpatialSoftmax


def test_spatial_softmax_finds_a_hot_pixel():
    # one sharp peak per channel: the expected coordinates are the peak's (x: column, y: row, both in [-1, 1])
    maps = torch.zeros(2, 3, 5, 9)
    peaks = [(0, 0), (4, 8), (2, 6)]  # (row, col)
    for k, (i, j) in enumerate(peaks):
        maps[:, k, i, j] = 50.0
    out = SpatialSoftmax(learn_temperature=False)(maps)
    xs, ys = torch.linspace(-1, 1, 9), torch.linspace(-1, 1, 5)
    expected = torch.tensor([[xs[j], ys[i]] for i, j in peaks]).reshape(-1)
    assert out.shape == (2, 6)
    torch.testing.assert_close(out, expected.expand(2, 6), atol=1e-6, rtol=0)
    # a flat map: the softmax is uniform, the expected position the image's centre
    torch.testing.assert_close(SpatialSoftmax()(torch.ones(1, 2, 4, 4)), torch.zeros(1, 4), atol=1e-6, rtol=0)


def test_spatial_softmax_temperature_sharpens_and_is_learned():
    maps = torch.zeros(1, 1, 1, 3)
    maps[..., 2] = 1.0  # a mild peak at the right end
    soft, sharp = SpatialSoftmax(temperature=10.0)(maps), SpatialSoftmax(temperature=0.01)(maps)
    assert 0 < soft[0, 0] < 0.1 and sharp[0, 0] > 0.999  # x of the expected position moves to the peak
    layer = SpatialSoftmax()
    layer(maps).sum().backward()
    assert layer.log_temperature.grad is not None and layer.log_temperature.grad != 0
    assert not list(SpatialSoftmax(learn_temperature=False).parameters())
    with pytest.raises(ValueError, match="temperature must be positive"):
        SpatialSoftmax(temperature=0.0)


@pytest.mark.parametrize("head", ["spatial_softmax", "flatten"])
def test_encoder_takes_any_leading_dims_and_equals_the_per_image_loop(head):
    torch.manual_seed(0)
    enc = ConvEncoder(3, channels=(4, 6), kernel_sizes=(5, 3), strides=(2, 2), head=head, image_size=(16, 12))
    images = torch.rand(2, 3, 3, 16, 12)  # [T, B, C, H, W]
    out = enc(images)
    assert out.shape == (2, 3, enc.out_features)
    assert enc.out_features == (12 if head == "spatial_softmax" else 6 * 4 * 3)  # 16x12 -> 8x6 -> 4x3
    loop = torch.stack([torch.stack([enc(images[t, b].unsqueeze(0))[0] for b in range(3)]) for t in range(2)])
    torch.testing.assert_close(out, loop, atol=1e-5, rtol=1e-5)
    assert enc(images[0, 0]).shape == (enc.out_features,)  # a single image, no batch dim


def test_encoder_refuses_bad_input_with_the_fix():
    enc = ConvEncoder(3, image_size=(8, 8))
    with pytest.raises(TypeError, match="ToTensorImage"):
        enc(torch.zeros(1, 3, 8, 8, dtype=torch.uint8))
    with pytest.raises(ValueError, match=r"\[\*B, 3, H, W\] \(channels first\)"):
        enc(torch.zeros(1, 8, 8, 3))  # channels last
    with pytest.raises(ValueError, match=r"built for \(8, 8\) images"):
        enc(torch.zeros(1, 3, 9, 8))
    with pytest.raises(ValueError, match="one entry per layer"):
        ConvEncoder(3, channels=(8, 8), kernel_sizes=(3,), strides=(1, 1))
    with pytest.raises(ValueError, match="needs image_size"):
        ConvEncoder(3, head="flatten")
    with pytest.raises(ValueError, match="head must be one of"):
        ConvEncoder(3, head="mean")
    with pytest.raises(ValueError, match="positive"):
        ConvEncoder(0)


def test_image_state_mlp_as_a_tensordict_module_trains_the_encoder():
    torch.manual_seed(0)
    net = ImageStateMLP(ConvEncoder(3, channels=(4, 4), kernel_sizes=(3, 3), strides=(2, 1)), 4, 2, hidden=(16,))
    actor = TensorDictModule(net, in_keys=["pixels", "observation"], out_keys=["action"])
    td = TensorDict({"pixels": torch.rand(5, 3, 12, 12), "observation": torch.randn(5, 4)}, batch_size=[5])
    action = actor(td)["action"]
    assert action.shape == (5, 2) and action.abs().max() < 1  # tanh output
    action.pow(2).sum().backward()
    grads = [p.grad for p in net.encoder.parameters()]
    assert all(g is not None for g in grads) and sum(g.abs().sum() for g in grads) > 0
    # the state changes the action: it is concatenated, not ignored
    other = td.clone().set("observation", td["observation"] + 1.0)
    assert not torch.allclose(actor(other)["action"], action.detach())
    with pytest.raises(ValueError, match=r"needs a state \[\*B, 4\]"):
        net(td["pixels"], td["observation"][:, :3])
    with pytest.raises(ValueError, match=r"needs a state \[\*B, 4\]"):
        net(td["pixels"])
    image_only = ImageStateMLP(ConvEncoder(3, channels=(4,), kernel_sizes=(3,), strides=(1,)), 0, 3)
    assert image_only(torch.rand(2, 3, 6, 6)).shape == (2, 3)


def test_random_shift_moves_each_image_by_its_own_offset_within_pad():
    # a hot pixel in the middle of each image lands pad - dy rows and pad - dx columns away, |shift| <= pad, and
    # over many images every offset in {-pad..pad} shows up in both axes
    pad, n = 2, 400
    images = torch.zeros(n, 3, 9, 9)
    images[:, :, 4, 4] = 1.0
    out = RandomShift(pad, generator=torch.Generator().manual_seed(0))(images)
    assert out.shape == images.shape
    where = out[:, 0].reshape(n, -1).argmax(-1)
    rows, cols = where // 9 - 4, where % 9 - 4
    assert out[:, 0].reshape(n, -1).sum(-1).eq(1).all()  # the pixel moved, not lost or smeared
    assert set(rows.tolist()) == set(cols.tolist()) == set(range(-pad, pad + 1))
    torch.testing.assert_close(out[:, 1], out[:, 0])  # the channels of an image move together
    # the same generator seed draws the same offsets: reproducible augmentation
    again = RandomShift(pad, generator=torch.Generator().manual_seed(0))(images)
    torch.testing.assert_close(again, out)


def test_random_shift_replicates_the_border_and_keeps_leading_dims():
    image = torch.arange(16.0).reshape(1, 1, 4, 4) / 16
    out = RandomShift(3, generator=torch.Generator().manual_seed(1))(image.expand(50, 2, 1, 4, 4))
    assert out.shape == (50, 2, 1, 4, 4)
    # a shift copies the nearest edge value in: every output value is one of the image's, no zeros padded in
    assert set(out.unique().tolist()) <= set(image.unique().tolist())
    assert (out != image).any()
    torch.testing.assert_close(RandomShift(0)(image), image)  # pad 0: the identity
    with pytest.raises(ValueError, match="non-negative integer"):
        RandomShift(-1)
    with pytest.raises(ValueError, match="non-negative integer"):
        RandomShift(1.5)
    with pytest.raises(ValueError, match="float images"):
        RandomShift(2)(torch.zeros(1, 3, 4, 4, dtype=torch.uint8))
