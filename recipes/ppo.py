"""ppo: PPO with the clipped surrogate (Schulman et al. 2017) on a Gymnasium task; presets ppo-pendulum, ppo-hopper.

Top to bottom: the flags (:class:`Config`: the on-policy flags of :mod:`rlblocks.recipes.training` and PPO's own),
a seeded env and MLP actor-critic (stable-baselines3's set-up: orthogonal init, a state-independent log-std
Gaussian whose samples the env clips to the bounds, Adam eps 1e-5, standardised advantages, 0.5 x MSE critic), the
loss (ours, :class:`rlblocks.losses.PPOLoss`, or with ``--loss torchrl-ppo`` TorchRL's ``ClipPPOLoss`` in the
identical loop) with TorchRL's GAE, the update (:class:`rlblocks.losses.OnPolicyUpdate`: GAE once per batch, then
``--epochs`` passes of ``--minibatch-size`` shuffled minibatches; ``--update auto``, the default, runs its fused twin
:class:`rlblocks.losses.fused_ppo_update.FusedPPOUpdate` where it covers the loss: the same steps on plain tensors),
and the shared loop (:func:`rlblocks.recipes.training.train_on_policy`: collection on ``--backend
direct|process|ray``, CSV logs and a ``metrics.csv``, checkpoints for ``--resume``, the evaluation and the
learning-curve PNG).

    rlblocks run ppo-pendulum --total-frames 100000 --seed 0
    rlblocks run ppo-pendulum --backend ray --workers 2 --num-envs 4
"""

from __future__ import annotations

from dataclasses import dataclass

from rlblocks.losses.fused_ppo_update import UPDATES, make_on_policy_update
from rlblocks.recipes._config import flag
from rlblocks.recipes.training import OnPolicyConfig, build_actor_critic, make_adam, parse_on_policy, train_on_policy

LOSSES = ("ppo", "torchrl-ppo")
#: The recipes this file runs: name -> the defaults it changes.
PRESETS = {
    "ppo-pendulum": {},
    "ppo-hopper": {"env": "Hopper-v5", "total_frames": 200_000, "frames_per_batch": 2048, "gamma": 0.99,
                   "lr": 3e-4},
}


@dataclass
class Config(OnPolicyConfig):
    loss: str = flag("ppo", "ppo (rlblocks' PPOLoss) or torchrl-ppo (TorchRL's ClipPPOLoss, same loop)",
                     choices=LOSSES)
    epochs: int = flag(10, "passes over each batch", range="[1, inf)")
    minibatch_size: int = flag(64, "samples per gradient step", range="[1, inf)")
    gae_lambda: float = flag(0.95, "GAE lambda", range="[0, 1]")
    clip_epsilon: float = flag(0.2, "PPO clip range", range="(0, inf)")
    entropy_coeff: float = flag(0.0, "PPO entropy bonus", range="[0, inf)")
    compile: bool = flag(False, "torch.compile the minibatch loss (pays on long runs)", shapes_run=False)
    update: str = flag("auto", "minibatch steps: fused (plain tensors, hand-written gradients: the same steps, ~4x "
                       "faster), plain (OnPolicyUpdate over the loss), auto (fused where it covers the networks and "
                       "loss, and --compile is off)", choices=UPDATES, shapes_run=False)


def make_loss(cfg: Config, actor, critic):
    """The clipped-surrogate loss on the modules' own parameters (``functional=False``: the collector's policy is the
    actor), with TorchRL's GAE as its value estimator."""
    from torchrl.objectives import ClipPPOLoss, ValueEstimators

    from rlblocks.losses import PPOLoss

    cls = PPOLoss if cfg.loss == "ppo" else ClipPPOLoss
    loss = cls(actor, critic, clip_epsilon=cfg.clip_epsilon, entropy_coeff=cfg.entropy_coeff,
               critic_coeff=cfg.critic_coeff, loss_critic_type=cfg.critic_loss,
               normalize_advantage=cfg.normalize_advantage, functional=False)
    loss.make_value_estimator(ValueEstimators.GAE, gamma=cfg.gamma, lmbda=cfg.gae_lambda)
    return loss


def main(argv=None, prog: str = "ppo", defaults: dict | None = None) -> dict:
    cfg = parse_on_policy(Config, PRESETS, argv, prog=prog, defaults=defaults, description=__doc__.splitlines()[0])
    env, actor, critic = build_actor_critic(cfg)
    loss = make_loss(cfg, actor, critic)
    optim = make_adam(loss.parameters(), lr=cfg.lr, eps=cfg.adam_eps)
    try:
        update = make_on_policy_update(loss, optim, update=cfg.update, compile=cfg.compile, epochs=cfg.epochs,
                                       minibatch_size=cfg.minibatch_size, max_grad_norm=cfg.max_grad_norm)
    except ValueError as err:
        raise SystemExit(str(err)) from None
    return train_on_policy(cfg, prog=prog, name=cfg.loss, env=env, actor=actor, loss=loss, optimizer=optim,
                           update=update)


if __name__ == "__main__":
    main()
