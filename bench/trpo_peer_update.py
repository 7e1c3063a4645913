"""Same rollout, same weights, both updates: sb3-contrib TRPO's ``train()`` against our TRPOLoss.step and critic.

Runs sb3-contrib TRPO on Hopper-v5 (8 envs, 2048-step batches, the settings of bench/policy_gradient.py). Before
each of its ``train()`` calls it copies sb3's policy into our actor and critic, gives our TRPOLoss the same rollout
(observations, actions, old log-probs, sb3's GAE advantages and returns) and our critic the same minibatch order
(numpy's permutations replayed), and prints how far apart the parameters are after the update.

Usage: ``python bench/trpo_peer_update.py [--updates 5] [--seed 0] [--kl-action-reduction mean|sum]
[--kl-direction new_old|old_new] [--damped-step-size true|false] [--delta 0.01] [--damping 0.1]``. With sb3-contrib's
conventions (the defaults here) the steps agree to float32 rounding; with the paper's joint KL
(``--kl-action-reduction sum``) they do not.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch
from tensordict import TensorDict

from rlblocks.losses import TRPOLoss
from rlblocks.modules import mlp_actor_critic
from rlblocks.recipes.training import make_adam, make_env


def _linears(module):
    return [m for m in module.modules() if isinstance(m, torch.nn.Linear)]


def _flat(layers, extra=()):
    return torch.cat([t.detach().reshape(-1) for m in layers for t in (m.weight, m.bias)] +
                     [t.detach().reshape(-1) for t in extra])


def main(argv=None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--updates", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--kl-action-reduction", default="mean", choices=["mean", "sum"])
    parser.add_argument("--kl-direction", default="new_old", choices=["new_old", "old_new"])
    parser.add_argument("--damped-step-size", default="true", choices=["true", "false"])
    parser.add_argument("--delta", type=float, default=0.01)
    parser.add_argument("--damping", type=float, default=0.1)
    args = parser.parse_args(argv)
    from sb3_contrib import TRPO
    from stable_baselines3.common.env_util import make_vec_env

    torch.set_num_threads(1)
    model = TRPO("MlpPolicy", make_vec_env("Hopper-v5", n_envs=8, seed=args.seed), n_steps=256, batch_size=128,
                 n_critic_updates=10, cg_max_steps=15, cg_damping=0.1, line_search_shrinking_factor=0.8,
                 line_search_max_iter=10, target_kl=0.01, gamma=0.99, gae_lambda=0.95, normalize_advantage=True,
                 learning_rate=1e-3, seed=args.seed, device="cpu", verbose=0)
    pol = model.policy
    actor, critic = mlp_actor_critic(make_env("Hopper-v5"), 64)
    scale = actor.module[0].module[1].state_independent_scale
    loss = TRPOLoss(actor, critic, delta=args.delta, damping=args.damping, cg_iters=15, backtrack_ratio=0.8,
                    max_backtracks=9, normalize_advantage=True, functional=False,
                    damped_step_size=args.damped_step_size == "true", kl_direction=args.kl_direction,
                    kl_action_reduction=args.kl_action_reduction)  # sb3-contrib tries 10 steps: 9 backtracks
    optim = make_adam(critic.parameters(), lr=1e-3, eps=1e-5)
    sb3_actor = [*_linears(pol.mlp_extractor.policy_net), pol.action_net]
    sb3_critic = [*_linears(pol.mlp_extractor.value_net), pol.value_net]
    train, rows = model.train, []

    def compare_then_train():
        with torch.no_grad():
            for ours, theirs in [(_linears(actor), sb3_actor), (_linears(critic), sb3_critic)]:
                for a, b in zip(ours, theirs, strict=True):
                    a.weight.copy_(b.weight), a.bias.copy_(b.bias)
            scale.copy_(pol.log_std)
        before = _flat(sb3_actor, [pol.log_std])
        buf, state = model.rollout_buffer, np.random.get_state()
        n = buf.buffer_size * buf.n_envs

        def flat(x):
            return torch.as_tensor(buf.swap_and_flatten(x.copy()), dtype=torch.float32)

        td = TensorDict({"observation": flat(buf.observations), "action": flat(buf.actions),
                         "action_log_prob": flat(buf.log_probs).reshape(n),
                         "advantage": flat(buf.advantages).reshape(n, 1),
                         "value_target": flat(buf.returns).reshape(n, 1)}, batch_size=[n])
        train()
        theirs_actor, theirs_critic = _flat(sb3_actor, [pol.log_std]), _flat(sb3_critic)
        np.random.set_state(state)  # replay sb3's permutations: the actor's full batch, then the critic's epochs
        info = loss.step(td[torch.as_tensor(np.random.permutation(n))])
        for _ in range(model.n_critic_updates):
            perm = torch.as_tensor(np.random.permutation(n))
            for start in range(0, n, model.batch_size):
                optim.zero_grad()
                loss.critic_loss(td[perm[start:start + model.batch_size]])["loss_critic"].backward()
                optim.step()
        ours_actor = _flat(_linears(actor), [scale])
        row = {"update": len(rows) + 1, "sb3 kl": model.logger.name_to_value.get("train/kl_divergence_loss"),
               "our kl": float(info["kl"]), "sb3 step": float((theirs_actor - before).norm()),
               "our step": float((ours_actor - before).norm()),
               "actor |diff|": float((ours_actor - theirs_actor).norm()),
               "critic max |diff|": float((_flat(_linears(critic)) - theirs_critic).abs().max())}
        rows.append(row)
        print("  ".join(f"{k} {v:.3g}" if isinstance(v, float) else f"{k} {v}" for k, v in row.items()), flush=True)

    model.train = compare_then_train
    model.learn(total_timesteps=2048 * args.updates)
    return rows


if __name__ == "__main__":
    main()
