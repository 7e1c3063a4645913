"""Shared builders for the loss tests: tiny actors and critics, and batches collected from them."""

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.modules import IndependentNormal, ProbabilisticActor, TanhNormal, ValueOperator

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


def make_actor(kind: str, obs_dim: int = 3, act_dim: int = 2, hidden: int = 8, *, device="cpu", dtype=torch.float32):
    """A small ProbabilisticActor: ``kind`` is "categorical" (act_dim actions), "tanh_normal" or "normal"."""
    if kind == "categorical":
        net = nn.Sequential(nn.Linear(obs_dim, hidden), nn.Tanh(), nn.Linear(hidden, act_dim))
        module = TensorDictModule(net.to(device, dtype), in_keys=["observation"], out_keys=["logits"])
        dist_keys, dist_cls = ["logits"], torch.distributions.Categorical
    else:
        net = nn.Sequential(
            nn.Linear(obs_dim, hidden), nn.Tanh(), nn.Linear(hidden, 2 * act_dim), NormalParamExtractor()
        )
        module = TensorDictModule(net.to(device, dtype), in_keys=["observation"], out_keys=["loc", "scale"])
        dist_keys, dist_cls = ["loc", "scale"], (TanhNormal if kind == "tanh_normal" else IndependentNormal)
    return ProbabilisticActor(
        module, in_keys=dist_keys, distribution_class=dist_cls, return_log_prob=True, default_interaction_type="random"
    )


def make_critic(obs_dim: int = 3, hidden: int = 8, *, device="cpu", dtype=torch.float32):
    net = nn.Sequential(nn.Linear(obs_dim, hidden), nn.Tanh(), nn.Linear(hidden, 1))
    return ValueOperator(net.to(device, dtype), in_keys=["observation"])


def make_batch(actor, n: int = 64, obs_dim: int = 3, *, seed: int = 0, device="cpu", dtype=torch.float32):
    """``n`` observations with actions and log-probs sampled from ``actor``, random advantages and targets."""
    g = torch.Generator().manual_seed(seed)
    td = TensorDict({"observation": torch.randn(n, obs_dim, generator=g, dtype=dtype)}, [n]).to(device)
    with torch.no_grad():
        actor(td)
    td["advantage"] = torch.randn(n, 1, generator=g, dtype=dtype).to(device)
    td["value_target"] = torch.randn(n, 1, generator=g, dtype=dtype).to(device)
    td["state_value"] = td["value_target"] + 0.3 * torch.randn(n, 1, generator=g, dtype=dtype).to(device)
    return td


def perturb_(module, scale: float = 0.3, seed: int = 1) -> None:
    """Move a module's parameters so that the likelihood ratios of older data differ from one."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.add_(scale * torch.randn(p.shape, generator=g, dtype=p.dtype).to(p.device))


@pytest.fixture
def builders():
    return {"actor": make_actor, "critic": make_critic, "batch": make_batch, "perturb": perturb_}


def make_composite_actor(obs_dim: int = 3, n_cat: int = 3, act_dim: int = 2, hidden: int = 8):
    """A two-head policy: a Categorical head ``("action", "discrete")`` and an IndependentNormal head
    ``("action", "continuous")`` in one ``CompositeDistribution``, with per-head log-probs."""
    from tensordict.nn import (
        CompositeDistribution,
        InteractionType,
        ProbabilisticTensorDictModule,
        ProbabilisticTensorDictSequential,
    )

    class Heads(nn.Module):
        def __init__(self):
            super().__init__()
            self.net = nn.Sequential(nn.Linear(obs_dim, hidden), nn.Tanh(), nn.Linear(hidden, n_cat + 2 * act_dim))

        def forward(self, obs):
            out = self.net(obs)
            logits, loc, scale = out.split([n_cat, act_dim, act_dim], -1)
            return logits, loc, nn.functional.softplus(scale) + 0.05

    params = TensorDictModule(Heads(), in_keys=["observation"], out_keys=[
        ("params", "discrete", "logits"), ("params", "continuous", "loc"), ("params", "continuous", "scale")])
    heads = ProbabilisticTensorDictModule(
        in_keys=["params"], out_keys=[("action", "discrete"), ("action", "continuous")],
        distribution_class=CompositeDistribution,
        distribution_kwargs={"distribution_map": {"discrete": torch.distributions.Categorical,
                                                  "continuous": IndependentNormal},
                             "name_map": {"discrete": ("action", "discrete"), "continuous": ("action", "continuous")}},
        return_log_prob=True, default_interaction_type=InteractionType.RANDOM,
    )  # fmt: skip
    return ProbabilisticTensorDictSequential(params, heads)
