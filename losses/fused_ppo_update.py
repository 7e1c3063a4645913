"""The fused on-policy update: :class:`~rlblocks.losses.OnPolicyUpdate`'s steps for PPO (and for TRPO / NPG's
critic) on plain tensors, with the gradients of the MLP actor and critic written out by hand.

A 64-sample minibatch step of a 64x64 MLP costs microseconds of arithmetic; through ``PPOLoss`` (TensorDicts,
``torch.distributions``, autograd's graph, the optimizer's Python) it costs ~2 ms on one CPU thread. This layer
takes the same steps without that machinery:

    per batch   GAE (the loss's value estimator, as OnPolicyUpdate), the data as tensors, a finiteness check
    per epoch   one ``torch.randperm`` (the same draws as :func:`~rlblocks.losses.epoch_minibatches`), one gather,
                the per-minibatch standardised advantages of the whole epoch at once
    per step    the actor's and critic's forward (``F.linear`` + activation), the clipped surrogate's gradient
                in closed form, backpropagation by hand into one flat gradient buffer (every parameter's ``.grad``
                is a view of it), the gradient-norm clip on that buffer, the optimizer's own ``step``

The optimizer is the caller's (its state and ``state_dict`` are as with OnPolicyUpdate, so checkpoints carry
over). The numbers are those of OnPolicyUpdate over ``PPOLoss`` / ``TRPOLoss.critic_loss`` up to float rounding
(``tests/losses/test_fused_ppo_update.py``). It covers what the recipes build (:func:`fused_update_supports`):
an MLP (``Linear`` layers, ``Tanh`` or ``ReLU`` between them) with a state-independent-scale diagonal Gaussian
(``IndependentNormal`` through ``AddStateIndependentNormalScale``, ``exp`` mapping), an MLP critic on the same
observation key, ``functional=False``, the ``l2`` critic loss, no value clipping, mean reduction. Anything else:
use :class:`~rlblocks.losses.OnPolicyUpdate`.
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from torch import Tensor

from rlblocks.modules.gaussian_sampler import MLPLayers, mlp_leaves

from .on_policy_update import loss_data_keys
from .ppo import PPOLoss
from .trust_region import TrustRegionLoss

__all__ = ["UPDATES", "FusedPPOUpdate", "fused_update_supports", "make_on_policy_update"]

#: ``make_on_policy_update``'s choices (the recipes' ``--update``).
UPDATES = ("auto", "fused", "plain")

_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)


def _check_loss(loss) -> str:
    """``"ppo"`` or ``"critic"`` (a trust-region loss: only its critic takes minibatch steps); TypeError else."""
    from tensordict.nn import AddStateIndependentNormalScale

    from rlblocks.modules.gaussian_sampler import GaussianSampler

    trust_region = isinstance(loss, TrustRegionLoss)
    if not trust_region and type(loss) is not PPOLoss:
        raise TypeError(f"the fused update runs rlblocks' PPOLoss or a TrustRegionLoss (TRPO, NPG); got "
                        f"{type(loss).__name__}: use OnPolicyUpdate")
    problems = []
    if getattr(loss, "functional", True):
        problems.append("functional=False (the loss must train the modules' own parameters)")
    if getattr(loss, "critic_network", None) is None or getattr(loss, "critic_coeff", None) is None:
        problems.append("a critic with critic_coeff")
    if getattr(loss, "loss_critic_type", None) != "l2":
        problems.append("loss_critic_type='l2'")
    if getattr(loss, "clip_value", None) is not None:
        problems.append("clip_value=None")
    if getattr(loss, "reduction", None) not in (None, "mean"):
        problems.append("reduction='mean'")
    if not trust_region:
        if getattr(loss, "delay_actor", False) or getattr(loss, "max_importance_ratio", None) is not None:
            problems.append("delay_actor=False and max_importance_ratio=None")
        if getattr(loss, "advantage_norm", None) is not None or tuple(
            getattr(loss, "normalize_advantage_exclude_dims", ()) or ()
        ):
            problems.append("no advantage_norm or normalize_advantage_exclude_dims")
        coeff = getattr(loss, "entropy_coeff", None)
        if not isinstance(coeff, Tensor) or coeff.numel() != 1:
            problems.append("one float entropy_coeff")
        keys = loss.tensor_keys
        if any(isinstance(getattr(keys, k), list) for k in ("action", "sample_log_prob")):
            problems.append("a single action key")
    if problems:
        raise TypeError(f"the fused update needs {', '.join(problems)}: use OnPolicyUpdate (--update plain)")
    if not trust_region:
        try:
            sampler = GaussianSampler(loss.actor_network)
        except TypeError as err:
            raise TypeError(f"{err} (the fused update needs the same actor: use OnPolicyUpdate)") from None
        tail = mlp_leaves(sampler.params_module.module)[-1]
        if not isinstance(tail, AddStateIndependentNormalScale) or tail.scale_mapping != "exp":
            raise TypeError("the fused update needs the actor's scale from AddStateIndependentNormalScale with "
                            "scale_mapping='exp' (a state-independent log-std): use OnPolicyUpdate")
    critic = loss.critic_network
    if len(critic.in_keys) != 1 or list(critic.out_keys) != [loss.tensor_keys.value]:
        raise TypeError(f"the fused update needs a critic reading one key and writing {loss.tensor_keys.value!r}; it "
                        f"reads {critic.in_keys} and writes {critic.out_keys}: use OnPolicyUpdate (--update plain)")
    networks = [(getattr(critic, "module", critic), "critic", ())]
    if not trust_region:
        networks.append((sampler.params_module.module, "actor", (AddStateIndependentNormalScale,)))
    for module, what, tail_types in networks:
        try:
            MLPLayers(module, what, tail=tail_types)
        except TypeError as err:
            raise TypeError(f"the fused update: {err}: use OnPolicyUpdate (--update plain)") from None
    return "critic" if trust_region else "ppo"


def fused_update_supports(loss) -> bool:
    """Whether :class:`FusedPPOUpdate` can run ``loss`` (see the module's docstring for what it covers)."""
    try:
        FusedPPOUpdate.check(loss)
    except TypeError:
        return False
    return True


class FusedPPOUpdate:
    """``update(batch) -> {name: float}``: the steps of ``OnPolicyUpdate(loss, optimizer, ...)`` on plain tensors.

    Args:
        loss: rlblocks' :class:`~rlblocks.losses.PPOLoss`, or a :class:`~rlblocks.losses.TrustRegionLoss`
            (TRPO / NPG: its ``step`` moves the actor once per batch, then the minibatches train the critic), on
            the MLP networks the module's docstring lists (else TypeError naming what to change).
        optimizer: over exactly the parameters the minibatch steps train (the loss's for PPO, the critic's for a
            trust-region loss).

    Keyword Args:
        epochs, minibatch_size, max_grad_norm: as :class:`~rlblocks.losses.OnPolicyUpdate` (the minibatch size
            is required here: no whole-batch REINFORCE step).

    Returns (per call): the trust-region step's ``kl``, ``accepted``, ``surrogate`` if any, and the last
    minibatch's diagnostics under the loss's own names (``loss_objective``, ``loss_critic``, ``clip_fraction``, ...).
    """

    check = staticmethod(_check_loss)

    def __init__(self, loss, optimizer: torch.optim.Optimizer, *, epochs: int = 10, minibatch_size: int = 64,
                 max_grad_norm: float | None = 0.5):
        if int(epochs) != epochs or epochs < 1:
            raise ValueError(f"epochs must be an integer >= 1; got {epochs}")
        if minibatch_size is None or int(minibatch_size) != minibatch_size or minibatch_size < 1:
            raise ValueError(f"minibatch_size must be an integer >= 1 (whole-batch steps: OnPolicyUpdate); got "
                             f"{minibatch_size}")
        self.mode = _check_loss(loss)
        self.loss, self.optimizer = loss, optimizer
        self.epochs, self.minibatch_size = int(epochs), int(minibatch_size)
        self.max_grad_norm = max_grad_norm if max_grad_norm and max_grad_norm > 0 else None
        self.keys = loss_data_keys(loss)
        critic = loss.critic_network
        (self.obs_key,) = critic.in_keys
        try:
            self.critic = MLPLayers(critic.module, "critic")
        except TypeError as err:
            raise TypeError(f"the fused update: {err}: use OnPolicyUpdate (--update plain)") from None
        params = self.critic.parameters()
        self.actor = self.log_std = None
        if self.mode == "ppo":
            from tensordict.nn import AddStateIndependentNormalScale

            from rlblocks.modules.gaussian_sampler import GaussianSampler

            sampler = GaussianSampler(loss.actor_network)
            if list(sampler.params_module.in_keys) != [self.obs_key]:
                raise TypeError(f"the fused update needs actor and critic on the same observation key; the actor "
                                f"reads {sampler.params_module.in_keys}, the critic {critic.in_keys}")
            try:
                self.actor = MLPLayers(sampler.params_module.module, "actor", tail=(AddStateIndependentNormalScale,))
            except TypeError as err:
                raise TypeError(f"the fused update: {err}: use OnPolicyUpdate (--update plain)") from None
            self.log_std = self.actor.tail.state_independent_scale
            self.scale_lb = float(self.actor.tail.scale_lb)
            params = [*self.actor.parameters(), self.log_std, *params]
        trained = [p for group in optimizer.param_groups for p in group["params"]]
        if {id(p) for p in trained} != {id(p) for p in params} or len(trained) != len(params):
            raise ValueError("the optimizer must hold exactly the parameters the minibatch steps train ("
                             + ("the actor's and the critic's" if self.mode == "ppo" else "the critic's")
                             + f": {len(params)} tensors); it holds {len(trained)}")
        self.params = params
        self.flat_grad = torch.zeros(sum(p.numel() for p in params), dtype=params[0].dtype, device=params[0].device)
        self.grads, offset = [], 0
        for p in params:
            self.grads.append(self.flat_grad[offset : offset + p.numel()].view_as(p))
            offset += p.numel()
        n_actor = 0 if self.actor is None else len(self.actor.linears) * 2
        self.actor_grads = self.grads[:n_actor]
        self.critic_grads = self.grads[len(params) - 2 * len(self.critic.linears):]
        self.log_std_grad = self.grads[n_actor] if self.actor is not None else None

    def _attach_grads(self) -> None:
        for p, g in zip(self.params, self.grads, strict=True):
            if p.grad is not g:
                p.grad = g

    def _adam_kernel(self):
        """The arguments of the fused Adam kernel that ``optimizer.step()`` would call, or None where the step must
        go through the optimizer (another optimizer, its state not yet created, options the kernel call here does
        not pass). Read once per batch: a ``load_state_dict`` or an lr schedule between batches is seen."""
        opt = self.optimizer
        if type(opt) is not torch.optim.Adam or len(opt.param_groups) != 1 or self.flat_grad.device.type != "cpu":
            return None
        group = opt.param_groups[0]
        if not group.get("fused") or group.get("amsgrad") or group.get("maximize") or group.get("capturable") or (
            group.get("differentiable") or group.get("decoupled_weight_decay") or isinstance(group["lr"], Tensor)
        ) or getattr(opt, "grad_scale", None) is not None or getattr(opt, "found_inf", None) is not None:
            return None
        states = [opt.state.get(p, {}) for p in group["params"]]
        if not all(len(st) and torch.is_tensor(st.get("step")) for st in states):
            return None
        grads = {id(p): g for p, g in zip(self.params, self.grads, strict=True)}
        beta1, beta2 = group["betas"]
        return ([*group["params"]], [grads[id(p)] for p in group["params"]], [st["exp_avg"] for st in states],
                [st["exp_avg_sq"] for st in states], [st["step"] for st in states],
                dict(amsgrad=False, lr=float(group["lr"]), beta1=float(beta1), beta2=float(beta2),
                     weight_decay=float(group["weight_decay"]), eps=float(group["eps"]), maximize=False))

    def _descend(self, kernel) -> None:
        if self.max_grad_norm is not None:  # clip_grad_norm_'s clip, on the one buffer that holds every gradient
            norm = torch.linalg.vector_norm(self.flat_grad)
            self.flat_grad.mul_((self.max_grad_norm / (norm + 1e-6)).clamp_(max=1.0))
        if kernel is None:
            self.optimizer.step()
        else:  # what Adam(fused=True).step() runs, without its per-call Python (a fifth of this step's time)
            params, grads, exp_avgs, exp_avg_sqs, steps, options = kernel
            torch._foreach_add_(steps, 1)
            torch._fused_adam_(params, grads, exp_avgs, exp_avg_sqs, [], steps, **options)

    def _data(self, batch: TensorDictBase):
        if getattr(self.loss, "value_estimator", None) is not None:
            with torch.no_grad():
                self.loss.value_estimator(batch)
        flat = batch.reshape(-1).select(*self.keys, strict=False)
        n = flat.shape[0]
        if self.minibatch_size > n:
            raise ValueError(f"minibatch_size {self.minibatch_size} is larger than the batch ({n} samples): collect "
                             "more frames per batch or pass a smaller minibatch_size")
        return flat, n

    def __call__(self, batch: TensorDictBase) -> dict[str, float]:
        flat, n = self._data(batch)
        k = self.loss.tensor_keys
        metrics = {}
        if self.mode == "critic":
            info = self.loss.step(flat)
            metrics.update(kl=float(info["kl"]), accepted=float(info["accepted"]), surrogate=float(info["surrogate"]))
        obs = flat.get(self.obs_key).detach()
        target = flat.get(k.value_target).detach().reshape(n, 1)
        self._attach_grads()
        with torch.no_grad():
            if self.mode == "ppo":
                metrics.update(self._ppo_epochs(flat, n, obs, target))
            else:
                metrics.update(self._critic_epochs(n, obs, target))
        return metrics

    def _critic_epochs(self, n: int, obs: Tensor, target: Tensor) -> dict[str, float]:
        mb = self.minibatch_size
        m = n // mb
        scale = 2.0 * float(self.loss.critic_coeff) / mb
        kernel = self._adam_kernel()
        retry = kernel is None
        for _ in range(self.epochs):
            perm = torch.randperm(n, device=obs.device)[: m * mb]
            obs_e, target_e = obs[perm].view(m, mb, -1), target[perm].view(m, mb, 1)
            for j in range(m):
                value, inputs = self.critic.forward(obs_e[j])
                self.critic.backward((value - target_e[j]).mul_(scale), inputs, self.critic_grads)
                self._descend(kernel)
                if retry:  # the optimizer's first step creates its state
                    kernel, retry = self._adam_kernel(), False
        return self._critic_metrics(value, target_e[m - 1])

    def _critic_metrics(self, value: Tensor, target: Tensor) -> dict[str, float]:
        out = {"loss_critic": float(self.loss.critic_coeff) * float((target - value).square().mean())}
        if getattr(self.loss, "log_explained_variance", True):
            resid = torch.var(target - value, correction=0, dim=0)
            total = torch.var(target, correction=0, dim=0)
            out["explained_variance"] = float(1.0 - resid / (total + torch.finfo(target.dtype).eps))
        return out

    def _ppo_epochs(self, flat: TensorDictBase, n: int, obs: Tensor, target: Tensor) -> dict[str, float]:
        loss, k, mb = self.loss, self.loss.tensor_keys, self.minibatch_size
        m = n // mb
        action = flat.get(k.action).detach()
        action = action.reshape(n, -1)
        old_log_prob = flat.get(k.sample_log_prob).detach().reshape(n)
        advantage = flat.get(k.advantage).detach().reshape(n)
        if getattr(loss, "check_finite", True) and not bool(torch.isfinite(advantage).all()):
            raise ValueError(f"the data's {k.advantage!r} has NaN or infinite entries: check the value estimator, "
                             "the critic's outputs and the rewards (e.g. a NaN reward or observation)")
        buffers = dict(loss.named_buffers())
        if "clip_epsilon_low" in buffers:
            low, high = float(buffers["clip_epsilon_low"]), float(buffers["clip_epsilon_high"])
        else:
            low = high = float(buffers["clip_epsilon"])
        ratio_low, ratio_high = 1.0 - low, 1.0 + high
        entropy_coeff = float(loss.entropy_coeff) if loss.entropy_bonus else 0.0
        critic_scale = 2.0 * float(loss.critic_coeff) / mb
        eps = torch.finfo(torch.float).resolution if advantage.dtype.is_floating_point else 1e-6  # PPOLoss's
        lb = self.scale_lb
        kernel = self._adam_kernel()
        retry = kernel is None
        for _ in range(self.epochs):
            perm = torch.randperm(n, device=obs.device)[: m * mb]
            obs_e, target_e = obs[perm].view(m, mb, -1), target[perm].view(m, mb, 1)
            action_e, old_e = action[perm].view(m, mb, -1), old_log_prob[perm].view(m, mb)
            adv = advantage[perm].view(m, mb)
            if loss.normalize_advantage and mb > 1:  # PPOLoss standardises each minibatch's advantages
                adv = (adv - adv.mean(1, keepdim=True)).div_(adv.std(1, keepdim=True).clamp_min_(eps))
            # d loss_objective / d log-ratio = -A r / mb where r A is the min of (r A, clip(r) A): A > 0 and
            # r <= 1 + eps_high, or A < 0 and r >= 1 - eps_low (inside the range both terms are equal); else 0
            neg_adv = adv.neg().div_(mb)
            positive = adv > 0
            for j in range(m):
                x = obs_e[j]
                loc, actor_inputs = self.actor.forward(x)
                std = self.log_std.exp()
                scale = std.clamp_min(lb)
                z = (action_e[j] - loc).div_(scale)
                log_ratio = (z.square().sum(-1).mul_(-0.5) - (scale.log().sum() + _HALF_LOG_2PI * z.shape[-1])
                             - old_e[j])
                ratio = log_ratio.exp()
                kept = torch.where(positive[j], ratio <= ratio_high, ratio >= ratio_low)
                d_log_prob = (neg_adv[j] * ratio).mul_(kept)
                # log N(a; loc, s): d/d loc = z / s; d/d s_i = (z_i^2 - 1) / s_i; the entropy's -c sum log s: -c / s_i
                self.actor.backward(d_log_prob.unsqueeze(-1) * z.div(scale), actor_inputs, self.actor_grads)
                d_scale = (d_log_prob @ z.square() - d_log_prob.sum() - entropy_coeff).div_(scale)
                torch.mul(d_scale.mul_(std), std >= lb, out=self.log_std_grad)
                value, critic_inputs = self.critic.forward(x)
                self.critic.backward((value - target_e[j]).mul_(critic_scale), critic_inputs, self.critic_grads)
                self._descend(kernel)
                if retry:  # the optimizer's first step creates its state
                    kernel, retry = self._adam_kernel(), False
        return self._ppo_metrics(ratio, log_ratio, adv[m - 1], scale, entropy_coeff, ratio_low, ratio_high,
                                 value, target_e[m - 1])

    def _ppo_metrics(self, ratio, log_ratio, adv, scale, entropy_coeff, ratio_low, ratio_high, value, target):
        """PPOLoss's outputs on the last minibatch (computed before its step, as OnPolicyUpdate reports them)."""
        clipped = ratio.clamp(ratio_low, ratio_high)
        objective = torch.maximum(ratio * -adv, clipped * -adv)
        out = {"loss_objective": float(objective.mean()), "clip_fraction": float((clipped != ratio).float().mean())}
        if self.loss.entropy_bonus:
            entropy = float((0.5 + _HALF_LOG_2PI + scale.log()).sum())
            out.update(entropy=entropy, loss_entropy=-entropy_coeff * entropy)
        critic = self._critic_metrics(value, target)
        out["loss_critic"] = critic.pop("loss_critic")
        out.update(critic)
        mean_ratio = ratio.mean()
        out["ESS"] = float(1.0 / (1.0 + torch.var(ratio / mean_ratio, correction=0)))
        out["kl_approx"] = float(-log_ratio.mean())
        out["max_ratio"], out["mean_ratio"] = float(ratio.max()), float(mean_ratio)
        return {key: v for key, v in out.items() if math.isfinite(v)}


def make_on_policy_update(loss, optimizer, *, update: str = "auto", compile: bool = False, epochs: int = 10,
                          minibatch_size: int | None = 64, max_grad_norm: float | None = 0.5):
    """The update of a recipe's ``--update``: ``"fused"`` (:class:`FusedPPOUpdate`), ``"plain"``
    (:class:`~rlblocks.losses.OnPolicyUpdate`, with ``compile``: over ``torch.compile`` of the minibatch loss), or
    ``"auto"``: fused where it covers the loss (:func:`fused_update_supports`) and ``compile`` is off, else plain.

    Raises ValueError naming the fix for ``"fused"`` with ``compile`` or with a loss it does not cover."""
    from .on_policy_update import OnPolicyUpdate

    if update not in UPDATES:
        raise ValueError(f"update must be one of {UPDATES}; got {update!r}")
    if update == "fused" and compile:
        raise ValueError("--compile true compiles the plain update's loss: pass --update plain with it (or drop "
                         "--compile)")
    if update == "fused" or (update == "auto" and not compile and minibatch_size is not None
                             and fused_update_supports(loss)):
        try:
            return FusedPPOUpdate(loss, optimizer, epochs=epochs, minibatch_size=minibatch_size,
                                  max_grad_norm=max_grad_norm)
        except TypeError as err:  # what the fused update does not cover: "auto" falls back to the plain update
            if update == "fused":
                raise ValueError(f"--update fused: {err}") from None
    minibatch_loss = None
    if compile:
        minibatch_loss = torch.compile(loss.critic_loss if isinstance(loss, TrustRegionLoss) else loss)
    return OnPolicyUpdate(loss, optimizer, epochs=epochs, minibatch_size=minibatch_size,
                          max_grad_norm=max_grad_norm, minibatch_loss=minibatch_loss)
