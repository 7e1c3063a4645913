"""Policy-optimization losses as TorchRL ``LossModule``s, over the pure math of :mod:`.functional` and
:mod:`.natural_gradient`.

``ReinforceLoss`` (Williams 1992), ``PPOLoss`` (Schulman et al. 2017), ``TRPOLoss`` (Schulman et al. 2015) and
``NPGLoss`` (Kakade 2001) build on TorchRL's PPO loss base: ``PPOLoss`` and ``ReinforceLoss`` are drop-ins for
TorchRL's ``ClipPPOLoss`` and ``ReinforceLoss`` (constructor, keys, outputs, composite actions, keyword calls), and
all four read TorchRL's keys and value estimators, so they swap with TorchRL's losses in the same loop. TRPO and
NPG share their base, ``TrustRegionLoss`` (:mod:`.trust_region`). ``FittedQLoss`` is fitted Q-iteration's loss.
``OnPolicyUpdate`` (:mod:`.on_policy_update`) is what one collected batch does to any of them (or to TorchRL's);
``FusedPPOUpdate`` (:mod:`.fused_ppo_update`) takes the same steps for PPO and TRPO/NPG's critic on plain tensors.
"""

from . import functional, natural_gradient
from .fitted_q import FittedQLoss, double_q_learning_target, q_learning_target
from .fused_ppo_update import FusedPPOUpdate
from .npg import NPGLoss
from .on_policy_update import OnPolicyUpdate, epoch_minibatches, loss_data_keys
from .ppo import PPOLoss
from .reinforce import ReinforceLoss
from .trpo import TRPOLoss
from .trust_region import TrustRegionLoss

__all__ = [
    "FittedQLoss",
    "double_q_learning_target",
    "q_learning_target",
    "FusedPPOUpdate",
    "NPGLoss",
    "OnPolicyUpdate",
    "PPOLoss",
    "ReinforceLoss",
    "TRPOLoss",
    "TrustRegionLoss",
    "epoch_minibatches",
    "functional",
    "loss_data_keys",
    "natural_gradient",
]
