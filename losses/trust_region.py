"""The trust-region losses' base: :class:`TrustRegionLoss`, what TRPO and NPG share, and the one-batch
:class:`NaturalGradientProblem` (surrogate / KL closures) that their ``step`` solves.

See :mod:`rlblocks.losses.trpo` (Schulman et al. 2015) and :mod:`rlblocks.losses.npg` (Kakade 2001).
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import CompositeDistribution, TensorDictModule, dispatch
from torch import distributions as D
from torchrl.objectives.ppo import _check_advantage_broadcast

from ._base import PolicyGradientLossBase
from ._shapes import sum_to_batch
from .functional import kl_divergence, standardize
from .natural_gradient import ParameterSnapshot, conjugate_gradient, natural_gradient_direction

__all__ = ["GaussianMLPProblem", "NaturalGradientProblem", "TrustRegionLoss"]


def _heads(dist) -> list[tuple[object, D.Distribution]]:
    """A composite (multi-head) policy's ``(name, distribution)`` pairs; a single distribution as one head."""
    return list(dist.dists.items()) if isinstance(dist, CompositeDistribution) else [(None, dist)]


_ARGS_DOC = """
    Args:
        actor_network: a probabilistic actor (Categorical, Normal, TanhNormal, composite multi-head, ...),
            ideally not sharing parameters with the critic.
        critic_network: a state-value module (optional if the data carries advantage and value target).

    Keyword Args:
        damping: Tikhonov damping of the Fisher matrix in CG (TRPO's code: 0.1).
        cg_iters: conjugate-gradient iterations (paper: 10); cg_residual_tol: stop when ``r^T r`` is below it.
        critic_coeff (0 or None: no critic loss), loss_critic_type ("l2": least squares, as the paper's value
            fit), normalize_advantage (default False), functional (default True), reduction ("mean"; None is the
            same), device (of the loss's buffers), separate_losses (keep the critic loss off parameters shared with
            the actor).
        kl_samples: samples per state for the Monte Carlo KL when the policy has no closed form.
"""


class TrustRegionLoss(PolicyGradientLossBase):
    """The base of :class:`~rlblocks.losses.TRPOLoss` and :class:`~rlblocks.losses.NPGLoss`.

    It validates the shared hyper-parameters, and gives ``forward`` (``loss_critic`` with grad and the detached
    ``surrogate``, ``kl_approx``, ``entropy``, ``explained_variance``), :meth:`critic_loss`, ``out_keys`` and
    :meth:`step`: the natural-gradient direction of one batch, the subclass's :meth:`take_step`, the restore of
    the actor's parameters when it is not accepted, and the CG / surrogate diagnostics.
    """

    kl_direction = "old_new"  # the KL the problem measures; TRPOLoss makes both configurable
    kl_action_reduction = "sum"

    def __init_subclass__(cls, **kwargs) -> None:
        super().__init_subclass__(**kwargs)
        if cls.__dict__.get("__doc__") and _ARGS_DOC not in cls.__doc__:  # the shared Args, once, after the class's
            cls.__doc__ += _ARGS_DOC

    def __init__(
        self,
        actor_network: TensorDictModule,
        critic_network: TensorDictModule | None = None,
        *,
        damping: float,
        cg_iters: int,
        cg_residual_tol: float,
        kl_samples: int,
        **loss_kwargs,
    ) -> None:
        if damping < 0:
            raise ValueError(f"damping must be >= 0 (TRPO's code uses 0.1); got {damping}")
        if int(cg_iters) != cg_iters or cg_iters < 1:
            raise ValueError(f"cg_iters must be a positive integer (the paper uses 10); got {cg_iters}")
        if cg_residual_tol < 0:
            raise ValueError(f"cg_residual_tol must be >= 0; got {cg_residual_tol}")
        if kl_samples < 1:
            raise ValueError(f"kl_samples must be >= 1; got {kl_samples}")
        super().__init__(actor_network, critic_network, **loss_kwargs)
        self.damping = float(damping)
        self.cg_iters, self.cg_residual_tol = int(cg_iters), float(cg_residual_tol)
        self.kl_samples = int(kl_samples)

    @staticmethod
    def check_radius(name: str, value: float) -> None:
        """The trust region's size (``delta`` / ``step_size``) must be positive."""
        if not value > 0:
            raise ValueError(f"{name} must be > 0 (the paper uses 0.01); got {value}")

    @property
    def out_keys(self):
        if self._out_keys is None:
            keys = ["surrogate", "kl_approx", "entropy"]
            self._out_keys = keys + (["loss_critic", "explained_variance"] if self._has_critic else [])
        return self._out_keys

    @out_keys.setter
    def out_keys(self, values):
        self._out_keys = values

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        return self._losses(tensordict)

    def critic_loss(self, tensordict: TensorDictBase) -> TensorDict:
        """``loss_critic`` and ``explained_variance`` only, without the actor's forward pass that ``forward`` spends
        on its diagnostics: for the critic's minibatch steps (the value target must be in the data, e.g. from the
        value estimator run once on the batch)."""
        return self._losses(tensordict, actor=False)

    def _losses(self, tensordict: TensorDictBase, actor: bool = True) -> TensorDict:
        """The critic loss (with grad) and, with ``actor``, the detached surrogate / KL / entropy diagnostics."""
        td = tensordict.clone(False)
        out = TensorDict()
        if not actor and not self._has_critic:
            raise ValueError(f"{type(self).__name__} has no critic loss: pass critic_network (and critic_coeff > 0)")
        if actor:
            advantage = self._advantage(td).detach()
            if self.normalize_advantage and advantage.numel() > 1:
                advantage = standardize(advantage)
            with torch.no_grad():
                log_weight, dist, kl_approx, _ = self._ratio_terms(td, advantage.shape[:-1])
                if log_weight.shape != advantage.shape:
                    _check_advantage_broadcast(advantage, log_weight)
                out["surrogate"] = self._reduce_loss(log_weight.exp() * advantage, td, reduction="mean")
                out["kl_approx"] = -log_weight.mean() if kl_approx is None else kl_approx.mean()
                out["entropy"] = self._entropy_terms(dist, advantage.shape[:-1])[0].mean()
        if self._has_critic:
            loss_critic, _, explained = self.loss_critic(td)
            out["loss_critic"] = self._reduce(loss_critic, td)
            if explained is not None:
                out["explained_variance"] = explained
        return out

    #: Take the step of a diagonal-Gaussian MLP actor on plain tensors (:class:`GaussianMLPProblem`: the same step
    #: up to float rounding, about twice as fast on CPU); False: always the general :class:`NaturalGradientProblem`.
    gaussian_fast_path = True

    def step(self, tensordict: TensorDictBase) -> TensorDict:
        """One update of the actor's parameters, in place; returns the diagnostics."""
        prob = GaussianMLPProblem.build(self, tensordict) if self.gaussian_fast_path else None
        if prob is None:
            prob = NaturalGradientProblem(self, tensordict.clone(False), self.kl_samples)
        surrogate0, g, s, shs, cg = prob.direction()
        nan = torch.full((), float("nan"), dtype=g.dtype, device=g.device)
        metrics, accepted = self.take_step(prob, surrogate0, g, s, shs)
        if not accepted:
            prob.snapshot.restore()
        metrics["cg_residual"] = nan if cg is None else cg.residual.detach()
        metrics["cg_iterations"] = torch.tensor(0 if cg is None else cg.iterations, device=g.device)
        metrics["surrogate"] = surrogate0
        return TensorDict(metrics, batch_size=[])

    def take_step(
        self, problem: NaturalGradientProblem, surrogate0: torch.Tensor, g: torch.Tensor, s: torch.Tensor,
        shs: torch.Tensor,
    ) -> tuple[dict[str, torch.Tensor], bool]:  # fmt: skip
        """Move the actor along the direction ``s`` (``g = grad L``, ``shs = s^T F s``, ``surrogate0 = L(theta_0)``);
        return the step's diagnostics and whether it is accepted (the parameters are restored when not)."""
        raise NotImplementedError(f"{type(self).__name__} must implement take_step")


class NaturalGradientProblem:
    """One batch's closures: the surrogate ``L(theta)``, the mean ``KL(pi_old || pi_theta)`` (or, with the loss's
    ``kl_direction="new_old"``, ``KL(pi_theta || pi_old)``; with ``kl_action_reduction="mean"``, divided by the
    number of action dimensions) and the parameters. A composite policy's KL is the sum of its heads' KLs (the KL
    of the joint, factorised policy)."""

    def __init__(self, loss: TrustRegionLoss, td: TensorDictBase, kl_samples: int) -> None:
        self.loss, self.td, self.kl_samples = loss, td, kl_samples
        with torch.no_grad():
            advantage = loss._advantage(td)
            if loss.normalize_advantage and advantage.numel() > 1:
                advantage = standardize(advantage)
        self.advantage = advantage.detach()
        self.adv_shape = advantage.shape[:-1]
        loss._require(td, "sample_log_prob", "build the actor with return_log_prob=True")
        loss._require(td, "action", "the behaviour action must be stored with the data")
        params = loss._actor_parameters()
        if not params:
            raise ValueError("the actor has no trainable parameters to update")
        self.snapshot = ParameterSnapshot(params)
        source = loss.actor_network_params if loss.functional else TensorDict.from_module(loss.actor_network)
        old_params = source.detach().clone()  # a copy: the old policy must not move with the in-place steps
        with torch.no_grad(), old_params.to_module(loss.actor_network, preserve_module_state=False):
            self.old_dist = loss.actor_network.get_dist(td)
        self._samples = {}

    def surrogate(self) -> torch.Tensor:
        log_weight = self.loss._log_weight(self.td, adv_shape=self.adv_shape)[0]
        if log_weight.shape != self.advantage.shape:
            _check_advantage_broadcast(self.advantage, log_weight)  # a flat [B] advantage: TorchRL's error
        return self.loss._reduce_loss(log_weight.exp() * self.advantage, self.td, reduction="mean")

    def mean_kl(self) -> torch.Tensor:
        new = self.loss._dist(self.td)
        new_old = self.loss.kl_direction == "new_old"
        mean_over_dims = self.loss.kl_action_reduction == "mean"  # sb3-contrib's convention
        if mean_over_dims and isinstance(new, CompositeDistribution):
            raise ValueError("kl_action_reduction='mean' averages one action's dimensions; a composite policy has "
                             "several heads: use kl_action_reduction='sum'")
        kl = 0.0
        for (name, old_head), (_, new_head) in zip(_heads(self.old_dist), _heads(new), strict=True):
            if new_old:  # KL(pi_theta || pi_old): closed form only
                try:
                    head_kl = kl_divergence(new_head, old_head, method="analytic")
                except NotImplementedError as err:
                    raise ValueError("kl_direction='new_old' needs a closed-form KL for this policy's distribution; "
                                     "use kl_direction='old_new'") from err
            else:
                head_kl = self._old_new_kl(name, old_head, new_head)
            dims = math.prod(new_head.event_shape) * head_kl.numel() // max(math.prod(self.adv_shape), 1)
            kl = kl + sum_to_batch(head_kl, self.adv_shape, "KL").unsqueeze(-1)
        if mean_over_dims:  # the per-dimension average: dims action dimensions per sample
            kl = kl / dims
        return self.loss._reduce_loss(kl, self.td, reduction="mean")

    def _old_new_kl(self, name, old, new) -> torch.Tensor:
        """``KL(pi_old || new)``: closed form when there is one, else a Monte Carlo estimate on samples drawn once."""
        if name not in self._samples:
            try:
                return kl_divergence(old, new, method="analytic")
            except NotImplementedError:  # sample once, so that the KL is a deterministic function of theta
                with torch.no_grad():
                    self._samples[name] = old.sample((self.kl_samples,))
        return kl_divergence(old, new, method="sample", samples=self._samples[name])

    def direction(self):
        loss = self.loss
        return natural_gradient_direction(
            self.surrogate, self.mean_kl, self.snapshot.params,
            damping=loss.damping, cg_iters=loss.cg_iters, cg_residual_tol=loss.cg_residual_tol,
        )  # fmt: skip

    @torch.no_grad()
    def evaluate(self, step: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Move to ``theta_0 + step`` and return ``(L(theta), mean KL)`` there."""
        self.snapshot.move(step)
        return self.surrogate(), self.mean_kl()


class GaussianMLPProblem:
    """:class:`NaturalGradientProblem` for the recipes' actor, on plain tensors: an MLP (``Linear`` layers with
    ``Tanh`` or ``ReLU``) and ``AddStateIndependentNormalScale`` (``exp``) under ``IndependentNormal``.

    The same closures without TensorDicts, ``torch.distributions`` or autograd: one forward at ``theta_0`` (kept for
    the old policy, the gradient and every Fisher product), the surrogate's gradient by hand, and ``F v`` in closed
    form. For a Gaussian ``N(mu_theta(s), diag(sigma^2))`` both KLs have the Hessian
    ``F = mean_s J_mu(s)^T diag(1 / sigma^2) J_mu(s) + diag(2)`` (log-std block) at ``theta_0``, so ``F v`` is one
    forward-mode pass of the MLP (``J_mu v``) and one backward pass; with ``kl_action_reduction="mean"`` it is
    divided by the action dimensions. Equal to the double-backward product up to float rounding. :meth:`build`
    returns None where the loss, actor or data are not of this kind (the caller takes the general problem).
    """

    def __init__(self, loss: TrustRegionLoss, mlp, obs: torch.Tensor, action: torch.Tensor,
                 old_log_prob: torch.Tensor, advantage: torch.Tensor) -> None:
        self.loss, self.mlp, self.obs, self.action = loss, mlp, obs, action
        self.old_log_prob, self.advantage = old_log_prob, advantage
        self.log_std = mlp.tail.state_independent_scale
        self.scale_lb = float(mlp.tail.scale_lb)
        self.params = [*mlp.parameters(), self.log_std]
        self.snapshot = ParameterSnapshot(self.params)
        self.n, self.dims = obs.shape[0], action.shape[-1]
        self.kl_weight = 1.0 / self.dims if loss.kl_action_reduction == "mean" else 1.0
        self.flat = torch.zeros(sum(p.numel() for p in self.params), dtype=obs.dtype, device=obs.device)
        with torch.no_grad():
            self.loc0, self.inputs0 = mlp.forward(obs)
            self.std0 = self.log_std.exp()
            self.scale0 = self.std0.clamp_min(self.scale_lb)

    @classmethod
    def build(cls, loss: TrustRegionLoss, td: TensorDictBase) -> GaussianMLPProblem | None:
        """The problem of ``td`` for ``loss``, or None where this fast path does not apply."""
        from tensordict.nn import AddStateIndependentNormalScale

        from rlblocks.modules.gaussian_sampler import GaussianSampler, MLPLayers

        k = loss.tensor_keys
        if loss.functional or loss.delay_actor or loss.max_importance_ratio is not None or (
            loss.reduction not in (None, "mean") or "_log_weight" in loss._overridden
            or "_get_cur_log_prob" in loss._overridden or "_reduce_loss" in loss._overridden
            or isinstance(k.sample_log_prob, list) or isinstance(k.action, list) or td.batch_dims < 1
        ):  # fmt: skip
            return None
        try:
            sampler = GaussianSampler(loss.actor_network)
            mlp = MLPLayers(sampler.params_module.module, "actor", tail=(AddStateIndependentNormalScale,))
        except TypeError:
            return None
        if sampler.mlp is None or mlp.tail is None or len(sampler.in_keys) != 1:
            return None
        params = [*mlp.parameters(), mlp.tail.state_independent_scale]
        if [id(p) for p in loss._actor_parameters()] != [id(p) for p in params] or loss._has_loss_mask(td):
            return None
        loss._require(td, "sample_log_prob", "build the actor with return_log_prob=True")
        loss._require(td, "action", "the behaviour action must be stored with the data")
        with torch.no_grad():
            advantage = loss._advantage(td)
        obs, action = td.get(sampler.in_keys[0]), td.get(k.action)
        old_log_prob = td.get(k.sample_log_prob)
        batch = tuple(td.batch_size)
        n = math.prod(batch)
        if not (isinstance(obs, torch.Tensor) and isinstance(action, torch.Tensor)
                and isinstance(old_log_prob, torch.Tensor)) or n < 1:
            return None
        d = mlp.tail.state_independent_scale.shape[-1]
        if (tuple(advantage.shape) != (*batch, 1) or tuple(action.shape) != (*batch, d)
                or tuple(old_log_prob.shape) not in (batch, (*batch, 1)) or tuple(obs.shape[:-1]) != batch
                or mlp.tail.state_independent_scale.dim() != 1 or obs.dtype != params[0].dtype):
            return None
        if old_log_prob.requires_grad:
            raise RuntimeError(f"tensordict stored {k.sample_log_prob} requires grad.")
        advantage = advantage.detach().reshape(n, 1)
        if loss.normalize_advantage and advantage.numel() > 1:
            advantage = standardize(advantage)
        return cls(loss, mlp, obs.detach().reshape(n, -1), action.detach().reshape(n, d),
                   old_log_prob.detach().reshape(n), advantage.reshape(n))

    def _grad_views(self, flat: torch.Tensor) -> list[torch.Tensor]:
        views, offset = [], 0
        for p in self.params:
            views.append(flat[offset : offset + p.numel()].view_as(p))
            offset += p.numel()
        return views

    def _log_prob(self, loc: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
        """``IndependentNormal(loc, scale).log_prob(action)`` (``torch.distributions.Normal``'s formula)."""
        lp = -((self.action - loc) ** 2) / (2 * scale**2) - scale.log() - math.log(math.sqrt(2 * math.pi))
        return lp.sum(-1)

    def _mean_kl(self, loc: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
        """The mean KL of the loss's direction and reduction (``torch.distributions``' Normal-Normal formula)."""
        p_loc, p_scale, q_loc, q_scale = self.loc0, self.scale0, loc, scale
        if self.loss.kl_direction == "new_old":
            p_loc, p_scale, q_loc, q_scale = loc, scale, self.loc0, self.scale0
        var_ratio = (p_scale / q_scale).pow(2)
        t1 = ((p_loc - q_loc) / q_scale).pow(2)
        kl = 0.5 * (var_ratio + t1 - 1 - var_ratio.log())
        return kl.sum(-1).mean() * self.kl_weight

    @torch.no_grad()
    def direction(self):
        """``(L(theta_0), g, s, s^T F s, cg)``, as
        :func:`~rlblocks.losses.natural_gradient.natural_gradient_direction` returns them."""
        loc, scale, std = self.loc0, self.scale0, self.std0
        ratio = (self._log_prob(loc, scale) - self.old_log_prob).exp()
        value = (ratio * self.advantage).mean()
        g = torch.zeros_like(self.flat)
        views = self._grad_views(g)
        d_lp = ratio * self.advantage / self.n  # d L / d log pi(a_i | s_i)
        z = (self.action - loc) / scale  # d log pi / d loc = z / scale, d log pi / d scale = (z^2 - 1) / scale
        self.mlp.backward(d_lp.unsqueeze(-1) * z / scale, self.inputs0, views[:-1])
        d_scale = (d_lp @ z.square() - d_lp.sum()) / scale
        torch.mul(d_scale * std, std >= self.scale_lb, out=views[-1])
        if not bool(torch.isfinite(g).all()):
            return value, g, torch.full_like(g, float("nan")), g.new_tensor(float("nan")), None
        loss = self.loss
        cg = conjugate_gradient(self.fisher_vector_product, g, damping=loss.damping, max_iters=loss.cg_iters,
                                residual_tol=loss.cg_residual_tol)
        return value, g, cg.solution, cg.solution.dot(self.fisher_vector_product(cg.solution)), cg

    @torch.no_grad()
    def fisher_vector_product(self, v: torch.Tensor) -> torch.Tensor:
        """``F v`` at ``theta_0`` (flat vectors in the parameters' order)."""
        if v.shape != self.flat.shape:
            raise ValueError(f"v must be a flat vector of {self.flat.numel()} elements (the parameter count); got "
                             f"{tuple(v.shape)}")
        dv = self._grad_views(v)
        linears, inputs = self.mlp.linears, self.inputs0
        last = len(linears) - 1
        dh = None
        for i, m in enumerate(linears):  # forward mode: d loc = J_mu v
            dz = torch.addmm(dv[2 * i + 1], inputs[i], dv[2 * i].t())
            if dh is not None:
                dz.addmm_(dh, m.weight.t())
            if i < last:
                if self.mlp.activation == "tanh":
                    dh = torch.ops.aten.tanh_backward(dz, inputs[i + 1])
                else:
                    dh = torch.ops.aten.threshold_backward(dz, inputs[i + 1], 0)
        out = torch.empty_like(v)
        views = self._grad_views(out)
        w = self.kl_weight
        self.mlp.backward(dz * (w / self.n / self.scale0.square()), inputs, views[:-1])
        torch.mul(dv[-1] * (2.0 * w), self.std0 >= self.scale_lb, out=views[-1])
        return out

    @torch.no_grad()
    def evaluate(self, step: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Move to ``theta_0 + step`` and return ``(L(theta), mean KL)`` there."""
        self.snapshot.move(step)
        loc = self.mlp.forward(self.obs)[0]
        scale = self.log_std.exp().clamp_min(self.scale_lb)
        surrogate = ((self._log_prob(loc, scale) - self.old_log_prob).exp() * self.advantage).mean()
        return surrogate, self._mean_kl(loc, scale)
