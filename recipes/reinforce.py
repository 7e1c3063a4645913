"""reinforce: REINFORCE with a learned state-value baseline (Williams 1992) on a Gymnasium task; preset
reinforce-cartpole.

Top to bottom: the flags (the on-policy flags of :mod:`rlblocks.recipes.training`), a seeded env and MLP
actor-critic, the loss (:class:`rlblocks.losses.ReinforceLoss`: the discounted reward-to-go of each step, minus the
critic's value), one gradient step per collected batch on the whole time-ordered batch
(:class:`rlblocks.losses.OnPolicyUpdate` with ``minibatch_size=None``: the reward-to-go runs along time), and the
shared loop (:func:`rlblocks.recipes.training.train_on_policy`).

    rlblocks run reinforce-cartpole --total-frames 100000 --seed 0
"""

from __future__ import annotations

from dataclasses import dataclass

from rlblocks.recipes.training import OnPolicyConfig, build_actor_critic, make_adam, parse_on_policy, train_on_policy

#: The recipes this file runs: name -> the defaults it changes.
PRESETS = {
    "reinforce-cartpole": {"env": "CartPole-v1", "gamma": 0.99, "lr": 3e-3, "frames_per_batch": 2000,
                           "total_frames": 100_000},
}


@dataclass
class Config(OnPolicyConfig):
    pass


def main(argv=None, prog: str = "reinforce", defaults: dict | None = None) -> dict:
    from rlblocks.losses import OnPolicyUpdate, ReinforceLoss

    cfg = parse_on_policy(Config, PRESETS, argv, prog=prog, defaults=defaults, description=__doc__.splitlines()[0])
    env, actor, critic = build_actor_critic(cfg)
    loss = ReinforceLoss(actor, critic, gamma=cfg.gamma, critic_coeff=cfg.critic_coeff,
                         loss_critic_type=cfg.critic_loss, normalize_advantage=cfg.normalize_advantage,
                         functional=False)
    optim = make_adam(loss.parameters(), lr=cfg.lr, eps=cfg.adam_eps)
    update = OnPolicyUpdate(loss, optim, epochs=1, minibatch_size=None, max_grad_norm=cfg.max_grad_norm)
    return train_on_policy(cfg, prog=prog, name="reinforce", env=env, actor=actor, loss=loss, optimizer=optim,
                           update=update)


if __name__ == "__main__":
    main()
