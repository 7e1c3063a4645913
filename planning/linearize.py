"""First-order dynamics and second-order cost expansions with ``torch.func``, vectorised over leading dims.

For ``x_{t+1} = f(x_t, u_t)`` and a stage cost ``l(x, u)`` (scalar), around a point ``(x, u)``:

    f(x + dx, u + du) ~ f(x, u) + f_x dx + f_u du,
    l(x + dx, u + du) ~ l + l_x^T dx + l_u^T du + 1/2 dx^T l_xx dx + du^T l_ux dx + 1/2 du^T l_uu du,

the expansions of iLQR / DDP (Mayne 1966; Li & Todorov 2004; Tassa, Erez & Todorov 2012). The functions are
written for one sample (``f(x[n], u[m]) -> [n]``, ``l(x[n], u[m]) -> []``) and must be ``torch.func``-traceable
(no ``.item()``, no in-place ops on the inputs, no data-dependent Python control flow); functions that already
broadcast over leading dims work too. Every leading dim of ``x`` and ``u`` is mapped with one ``vmap``; with
``vectorized=True`` (functions that broadcast, each output row depending on its own input row only) plain
autograd passes replace ``vmap``, with less overhead.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor
from torch.func import grad, jacrev, vmap

__all__ = ["batched", "linearize", "quadratize", "quadratize_final"]


def _flat(*tensors: Tensor) -> tuple[tuple[int, ...], list[Tensor]]:
    shapes = [t.shape[:-1] for t in tensors]
    # torch.broadcast_shapes costs tens of microseconds, a sizeable part of a small iLQR iteration: skip it if equal
    lead = shapes[0] if all(s == shapes[0] for s in shapes) else torch.broadcast_shapes(*shapes)
    return tuple(lead), [t.expand(*lead, t.shape[-1]).reshape(-1, t.shape[-1]) for t in tensors]


def _hessian(fn: Callable, argnums=0) -> Callable:
    # reverse-over-reverse: torch.func.hessian is forward-over-reverse, whose first use imports torch's jvp
    # decompositions through torch.jit.script (a FutureWarning in torch 2.14); for the few inputs here both are cheap
    return jacrev(jacrev(fn, argnums=argnums), argnums=argnums)


def _scalar(fn: Callable) -> Callable:
    def wrapped(*args):
        out = fn(*args)
        if out.numel() != 1:
            raise ValueError(f"a cost must return a scalar per sample; got shape {tuple(out.shape)}")
        return out.reshape(())

    return wrapped


def batched(fn: Callable, *args: Tensor) -> Tensor:
    """``fn`` (written for one sample) applied over the broadcast leading dims of ``args`` by one ``vmap``."""
    lead, flat = _flat(*args)
    out = vmap(fn)(*flat)
    return out.reshape(*lead, *out.shape[1:])


def _rows(y: Tensor, inputs: tuple[Tensor, ...], create_graph: bool = False) -> list[Tensor]:
    """Per-sample Jacobians ``[N, k, d_j]`` of ``y [N, k]``: one backward pass of ``y[:, i].sum()`` per output i,
    exact because sample i's output depends on sample i's input only (what ``vectorized=True`` promises)."""
    rows = [torch.autograd.grad(y[..., i].sum(), inputs, retain_graph=True, create_graph=create_graph,
                                allow_unused=True) for i in range(y.shape[-1])]
    return [torch.stack([torch.zeros_like(inp) if r[j] is None else r[j] for r in rows], -2)
            for j, inp in enumerate(inputs)]


def _leaves(*tensors: Tensor) -> tuple[Tensor, ...]:
    return tuple(t.detach().requires_grad_() for t in tensors)


def _check_cost(out: Tensor, n_samples: int) -> Tensor:
    if out.shape != (n_samples,):
        raise ValueError(f"a vectorized cost must return one scalar per sample, shape ({n_samples},); "
                         f"got {tuple(out.shape)}")
    return out


def linearize(dynamics: Callable, x: Tensor, u: Tensor, *, vectorized: bool = False) -> tuple[Tensor, Tensor]:
    """Jacobians ``f_x [*L, n, n]`` and ``f_u [*L, n, m]`` of ``dynamics`` at ``x [*L, n]``, ``u [*L, m]``.

    ``vectorized=True`` (dynamics that broadcast over leading dims) uses n plain backward passes instead of
    ``vmap(jacrev)``: the same numbers, about 2-3x less overhead for small n.
    """
    lead, (xf, uf) = _flat(x, u)
    if vectorized:
        with torch.enable_grad():
            xf, uf = _leaves(xf, uf)
            fx, fu = _rows(dynamics(xf, uf), (xf, uf))
    else:
        fx, fu = vmap(jacrev(dynamics, argnums=(0, 1)))(xf, uf)
    if fx.shape[-2:] != (x.shape[-1], x.shape[-1]):
        raise ValueError(f"dynamics must map x[n], u[m] to x'[n] with n={x.shape[-1]}; got f_x {tuple(fx.shape[1:])}")
    return fx.reshape(*lead, *fx.shape[1:]), fu.reshape(*lead, *fu.shape[1:])


def quadratize(cost: Callable, x: Tensor, u: Tensor, *, vectorized: bool = False
               ) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Stage-cost derivatives ``l_x [*L, n]``, ``l_u [*L, m]``, ``l_xx [*L, n, n]``, ``l_ux [*L, m, n]``, ``l_uu``.

    One reverse-over-reverse pass (the gradient rides along as the auxiliary output of its own Jacobian), or
    with ``vectorized=True`` one gradient and n + m backward passes through it.
    """
    lead, (xf, uf) = _flat(x, u)
    n = xf.shape[-1]
    if vectorized:
        with torch.enable_grad():
            xf, uf = _leaves(xf, uf)
            lx, lu = torch.autograd.grad(_check_cost(cost(xf, uf), xf.shape[0]).sum(), (xf, uf), create_graph=True)
            hx, hu = _rows(torch.cat([lx, lu], -1), (xf, uf))
        lx, lu, lxx, lux, luu = lx.detach(), lu.detach(), hx[:, :n], hx[:, n:], hu[:, n:]
    else:
        gfn = grad(_scalar(cost), argnums=(0, 1))
        jac = jacrev(lambda a, b: (gfn(a, b),) * 2, argnums=(0, 1), has_aux=True)
        ((lxx, _), (lux, luu)), (lx, lu) = vmap(jac)(xf, uf)
    return tuple(t.reshape(*lead, *t.shape[1:]) for t in (lx, lu, lxx, lux, luu))


def quadratize_final(final_cost: Callable, x: Tensor, *, vectorized: bool = False) -> tuple[Tensor, Tensor]:
    """``l_x [*L, n]`` and ``l_xx [*L, n, n]`` of a terminal cost ``l_f(x[n]) -> []``."""
    lead, (xf,) = _flat(x)
    if vectorized:
        with torch.enable_grad():
            (xf,) = _leaves(xf)
            (lx,) = torch.autograd.grad(_check_cost(final_cost(xf), xf.shape[0]).sum(), xf, create_graph=True)
            (lxx,) = _rows(lx, (xf,))
        lx = lx.detach()
    else:
        c = _scalar(final_cost)
        lx, lxx = vmap(grad(c))(xf), vmap(_hessian(c))(xf)
    return lx.reshape(*lead, *lx.shape[1:]), lxx.reshape(*lead, *lxx.shape[1:])
