"""trpo: trust-region policy optimisation (Schulman et al. 2015) and the natural policy gradient (Kakade 2001) on a
Gymnasium task; presets trpo-pendulum, npg-pendulum, trpo-hopper.

Top to bottom: the flags (:class:`Config`: the on-policy flags of :mod:`rlblocks.recipes.training` and the trust
region's), a seeded env and MLP actor-critic (stable-baselines3's set-up), the loss
(:class:`rlblocks.losses.TRPOLoss`: a conjugate-gradient natural direction and a KL line search; ``--loss npg``:
:class:`rlblocks.losses.NPGLoss`, the normalised natural step) with TorchRL's GAE, the update
(:class:`rlblocks.losses.OnPolicyUpdate`: one trust-region actor step per batch, on plain tensors for this MLP
Gaussian actor (:class:`rlblocks.losses.trust_region.GaussianMLPProblem`: closed-form Fisher-vector products), then
``--epochs`` passes of critic minibatches with Adam; ``--update auto``, the default, takes those critic steps with
:class:`rlblocks.losses.fused_ppo_update.FusedPPOUpdate`: the same steps on plain tensors), and the shared loop
(:func:`rlblocks.recipes.training.train_on_policy`). The presets use sb3-contrib TRPO's critic set-up (10 epochs of
128-sample MSE steps, no gradient clipping, 15 CG iterations).

    rlblocks run trpo-pendulum --total-frames 100000 --seed 0
"""

from __future__ import annotations

from dataclasses import dataclass

from rlblocks.losses.fused_ppo_update import UPDATES, make_on_policy_update
from rlblocks.recipes._config import flag
from rlblocks.recipes.training import OnPolicyConfig, build_actor_critic, make_adam, parse_on_policy, train_on_policy

LOSSES = ("trpo", "npg")
_SB3_CRITIC = {"minibatch_size": 128, "critic_coeff": 1.0, "max_grad_norm": 0.0, "cg_iters": 15}
_HOPPER = {"env": "Hopper-v5", "total_frames": 200_000, "frames_per_batch": 2048, "gamma": 0.99, "lr": 1e-3}
#: The recipes this file runs: name -> the defaults it changes.
PRESETS = {
    "trpo-pendulum": _SB3_CRITIC,
    "npg-pendulum": {**_SB3_CRITIC, "loss": "npg"},
    "trpo-hopper": {**_SB3_CRITIC, **_HOPPER},
}


@dataclass
class Config(OnPolicyConfig):
    loss: str = flag("trpo", "trpo (KL line search) or npg (normalised natural step)", choices=LOSSES)
    epochs: int = flag(10, "critic passes over each batch", range="[1, inf)")
    minibatch_size: int = flag(64, "samples per critic step", range="[1, inf)")
    gae_lambda: float = flag(0.95, "GAE lambda", range="[0, 1]")
    delta: float = flag(0.01, "TRPO KL radius / NPG step size", range="(0, inf)")
    cg_iters: int = flag(10, "conjugate-gradient iterations", range="[1, inf)")
    damped_step_size: bool = flag(False,
        "TRPO: size the step with s^T (F + damping I) s, as sb3-contrib and Schulman's code do")
    kl_direction: str = flag("old_new",
        "TRPO: the trust region's KL, old_new = KL(pi_old || pi) (the paper's) or new_old (sb3-contrib's)",
        choices=("old_new", "new_old"))
    kl_action_reduction: str = flag("sum",
        "TRPO: the KL over action dims, sum (the joint policy's, the paper's) or mean (sb3-contrib's)",
        choices=("sum", "mean"))
    compile: bool = flag(False, "torch.compile the critic's minibatch loss (pays on long runs)", shapes_run=False)
    update: str = flag("auto", "minibatch steps: fused (plain tensors, hand-written gradients: the same steps, ~4x "
                       "faster), plain (OnPolicyUpdate over the loss), auto (fused where it covers the networks and "
                       "loss, and --compile is off)", choices=UPDATES, shapes_run=False)


def make_loss(cfg: Config, actor, critic):
    """TRPO's or NPG's loss on the modules' own parameters, with TorchRL's GAE as its value estimator."""
    from torchrl.objectives import ValueEstimators

    from rlblocks.losses import NPGLoss, TRPOLoss

    common = dict(critic_coeff=cfg.critic_coeff, loss_critic_type=cfg.critic_loss,
                  normalize_advantage=cfg.normalize_advantage, functional=False)
    if cfg.loss == "trpo":
        loss = TRPOLoss(actor, critic, delta=cfg.delta, cg_iters=cfg.cg_iters, damped_step_size=cfg.damped_step_size,
                        kl_direction=cfg.kl_direction, kl_action_reduction=cfg.kl_action_reduction, **common)
    else:
        loss = NPGLoss(actor, critic, step_size=cfg.delta, cg_iters=cfg.cg_iters, **common)
    loss.make_value_estimator(ValueEstimators.GAE, gamma=cfg.gamma, lmbda=cfg.gae_lambda)
    return loss


def main(argv=None, prog: str = "trpo", defaults: dict | None = None) -> dict:
    cfg = parse_on_policy(Config, PRESETS, argv, prog=prog, defaults=defaults, description=__doc__.splitlines()[0])
    env, actor, critic = build_actor_critic(cfg)
    loss = make_loss(cfg, actor, critic)
    optim = make_adam(critic.parameters(), lr=cfg.lr, eps=cfg.adam_eps)  # the actor moves by the trust-region step
    try:
        update = make_on_policy_update(loss, optim, update=cfg.update, compile=cfg.compile, epochs=cfg.epochs,
                                       minibatch_size=cfg.minibatch_size, max_grad_norm=cfg.max_grad_norm)
    except ValueError as err:
        raise SystemExit(str(err)) from None
    return train_on_policy(cfg, prog=prog, name=cfg.loss, env=env, actor=actor, loss=loss, optimizer=optim,
                           update=update)


if __name__ == "__main__":
    main()
