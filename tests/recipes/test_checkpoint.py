"""Recipe plumbing: checkpoints restore weights, optimizer state, counters and RNG state exactly."""

import random

import numpy as np
import pytest
import torch

from rlblocks.recipes.checkpoint import load_checkpoint, save_checkpoint
from rlblocks.recipes.metrics import plot_learning_curve


def _trained_pair(seed):
    torch.manual_seed(seed)
    net = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.Tanh(), torch.nn.Linear(4, 1))
    opt = torch.optim.Adam(net.parameters(), lr=1e-2)
    for _ in range(3):
        opt.zero_grad()
        net(torch.randn(8, 3)).pow(2).mean().backward()
        opt.step()
    return net, opt


def test_checkpoint_round_trip_is_exact(tmp_path):
    net, opt = _trained_pair(0)
    path = save_checkpoint(tmp_path / "ck.pt", modules={"net": net}, optimizers={"opt": opt}, frames=1234,
                           extra={"best": 1.5})
    expected_draws = (random.random(), np.random.rand(), torch.rand(2))

    other, other_opt = _trained_pair(1)
    assert not torch.equal(other[0].weight, net[0].weight)
    meta = load_checkpoint(path, modules={"net": other}, optimizers={"opt": other_opt})
    assert meta == {"frames": 1234, "extra": {"best": 1.5}}
    for a, b in zip(net.state_dict().values(), other.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    sa, sb = opt.state_dict()["state"], other_opt.state_dict()["state"]
    for k in sa:
        assert torch.equal(sa[k]["exp_avg"], sb[k]["exp_avg"]) and torch.equal(sa[k]["step"], sb[k]["step"])
    # RNG states came back too: the next draws repeat those taken right after saving.
    draws = (random.random(), np.random.rand(), torch.rand(2))
    assert draws[0] == expected_draws[0] and draws[1] == expected_draws[1]
    assert torch.equal(draws[2], expected_draws[2])


def test_checkpoint_errors_name_the_problem(tmp_path):
    net, opt = _trained_pair(0)
    with pytest.raises(FileNotFoundError, match="without --resume"):
        load_checkpoint(tmp_path / "missing.pt", modules={"net": net}, optimizers={})
    path = save_checkpoint(tmp_path / "ck.pt", modules={"net": net}, optimizers={}, frames=0)
    with pytest.raises(KeyError, match="critic"):
        load_checkpoint(path, modules={"critic": net}, optimizers={})


def test_learning_curve_png(tmp_path):
    png = plot_learning_curve({"a": ([0, 1, 2], [1.0, 2.0, 1.5]), "b": ([0, 2], [0.0, 1.0])}, tmp_path / "c.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
