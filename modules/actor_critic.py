"""MLP actor and critic for a Gymnasium task, set up as stable-baselines3's on-policy defaults set them up.

:func:`mlp_actor_critic` builds a TorchRL ``ProbabilisticActor`` and a ``ValueOperator`` (two tanh hidden layers
each, no shared parameters) over an env's ``observation``: a ``Categorical`` for a discrete action space, else a
diagonal Gaussian ``N(mu(s), diag(exp(log_std)))`` with a state-independent log-std (SB3's ``DiagGaussian``;
``policy="tanh-normal"`` for TorchRL's ``TanhNormal`` instead). :func:`orthogonal_init_` is SB3's ``ortho_init``
(Saxe et al. 2014 orthogonal matrices; gains from the PPO implementation details of Engstrom et al. 2020).
"""

from __future__ import annotations

import math

import torch

__all__ = ["POLICIES", "mlp_actor_critic", "orthogonal_init_"]

#: The continuous-action distributions :func:`mlp_actor_critic` builds.
POLICIES = ("normal", "tanh-normal")


def mlp_actor_critic(env, hidden: int, policy: str = "normal"):
    """``(actor, critic)`` for ``env`` (a TorchRL env with an ``observation`` vector), ``hidden`` units per layer.

    The actor writes ``action`` and ``action_log_prob`` (``return_log_prob=True``), as TorchRL's PPO losses read."""
    from tensordict.nn import AddStateIndependentNormalScale, NormalParamExtractor, TensorDictModule
    from torchrl.data import Categorical as CategoricalSpec
    from torchrl.modules import MLP, IndependentNormal, ProbabilisticActor, TanhNormal, ValueOperator

    if policy not in POLICIES:
        raise ValueError(f"policy must be one of {POLICIES}; got {policy!r}")
    obs_dim = env.observation_spec["observation"].shape[-1]
    spec = env.action_spec_unbatched
    discrete = isinstance(spec, CategoricalSpec)
    act_dim = spec.n if discrete else spec.shape[-1]
    out = act_dim if discrete or policy == "normal" else 2 * act_dim
    body = MLP(in_features=obs_dim, out_features=out, num_cells=[hidden, hidden], activation_class=torch.nn.Tanh)
    if discrete:
        module = TensorDictModule(body, in_keys=["observation"], out_keys=["logits"])
        actor = ProbabilisticActor(
            module, in_keys=["logits"], spec=spec, distribution_class=torch.distributions.Categorical,
            return_log_prob=True,
        )
    else:
        if policy == "normal":  # N(mu(s), diag(exp(log_std))), log_std a free parameter initialised at 0
            net, dist = torch.nn.Sequential(body, AddStateIndependentNormalScale(act_dim)), IndependentNormal
            dist_kwargs = {"validate_args": False}
        else:
            net, dist = torch.nn.Sequential(body, NormalParamExtractor()), TanhNormal
            dist_kwargs = {"low": spec.space.low, "high": spec.space.high}
        module = TensorDictModule(net, in_keys=["observation"], out_keys=["loc", "scale"])
        actor = ProbabilisticActor(
            module, in_keys=["loc", "scale"], spec=spec, distribution_class=dist, distribution_kwargs=dist_kwargs,
            return_log_prob=True,
        )
    critic = ValueOperator(
        MLP(in_features=obs_dim, out_features=1, num_cells=[hidden, hidden], activation_class=torch.nn.Tanh),
        in_keys=["observation"],
    )
    return actor, critic


@torch.no_grad()
def orthogonal_init_(module: torch.nn.Module, head_gain: float) -> None:
    """Orthogonal weights with gain sqrt(2) and zero biases for the hidden layers, ``head_gain`` for the output
    layer (stable-baselines3's ``ortho_init``: 0.01 for the policy head, 1 for the value head)."""
    layers = [m for m in module.modules() if isinstance(m, torch.nn.Linear)]
    for i, layer in enumerate(layers):
        torch.nn.init.orthogonal_(layer.weight, gain=head_gain if i == len(layers) - 1 else math.sqrt(2))
        torch.nn.init.zeros_(layer.bias)
