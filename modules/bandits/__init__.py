"""The bandit agents, batched TensorDict modules: ``agent.py`` (the base: state, checks, ties, the TensorDict layer),
``epsilon_greedy.py``, ``ucb1.py``, ``thompson.py`` (with exact Gamma / Beta samplers), ``linucb.py``, all in plain
torch; ``fused.py`` (with ``counts.cpp``, ``thompson.cpp``) their C++ variants, which ``fused=True`` builds.

Every agent keeps the state of a batch ``[*B]`` of independent instances in registered buffers (``counts [*B, K]``
``n_a``, ``sums [*B, K]`` ``S_a = sum of rewards of arm a``, plus what the algorithm needs), on the device given at
construction (``.to()`` moves it), and the rounds observed ``t = sum_a n_a`` (the same in every instance) as the int
``plays``, saved in ``state_dict`` as extra state. Two layers:

* tensors: ``select(context=None) -> action [*B]`` and ``observe(action, reward, context=None)`` (``[*B]`` for one
  step or ``[*B, T]`` for T steps at once), the fast path of ``rlblocks.collectors.run_bandit``;
* TensorDict: ``forward(td)`` writes ``td["action"]`` (so an agent is a ``torchrl.collectors.Collector`` policy) and
  ``update(td)`` reads ``action``, ``("next", "reward")`` and (contextual agents) ``"observation"`` from a collected
  TensorDict shaped ``[*B]`` or ``[*B, T]``. Keys are renamed with ``set_keys``.

Ties. ``ties="first"`` takes the lowest arm index among exact maxima (``torch.argmax``'s rule, and mabwiser's);
``ties="random"`` takes a uniform arm among them with the agent's own ``torch.Generator``. Randomness (exploration,
posterior samples, random ties) comes only from that generator, seeded by ``seed`` / ``set_seed`` (``None``: from
torch's global RNG).
"""

from .agent import BanditAgent
from .epsilon_greedy import EpsilonGreedy
from .linucb import LinUCB, sherman_morrison
from .thompson import ThompsonSampling, sample_beta, sample_gamma
from .ucb1 import UCB1

__all__ = ["BanditAgent", "EpsilonGreedy", "LinUCB", "ThompsonSampling", "UCB1", "sample_beta", "sample_gamma",
           "sherman_morrison"]
