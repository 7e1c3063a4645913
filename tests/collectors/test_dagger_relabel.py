"""ExpertRelabel as a Collector postproc writes exactly the expert's actions for the visited observations."""

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.envs import StepCounter, TransformedEnv

from rlblocks.collectors.dagger import ExpertRelabel, expert_action
from rlblocks.envs.control import LinearQuadraticEnv


def lq_env(batch=4, seed=0):
    A, B = torch.tensor([[1.0, 0.1], [0.0, 1.0]]), torch.tensor([[0.0], [0.1]])
    env = LinearQuadraticEnv(A, B, torch.eye(2), torch.eye(1), noise_cov=0.01 * torch.eye(2), batch_size=[batch],
                             seed=seed)
    return TransformedEnv(env, StepCounter(10))


K = torch.tensor([[3.0, 2.5]])
EXPERT = TensorDictModule(lambda x: -(x @ K.T), in_keys=["observation"], out_keys=["action"])


def collect(postproc, frames=40):
    from torchrl.collectors import Collector

    env = lq_env()
    random_policy = TensorDictModule(lambda x: torch.randn(*x.shape[:-1], 1), in_keys=["observation"],
                                     out_keys=["action"])
    collector = Collector(env, random_policy, frames_per_batch=frames, total_frames=frames, postproc=postproc)
    try:
        return next(iter(collector))
    finally:
        collector.shutdown()


def test_relabel_writes_the_experts_actions_for_the_visited_observations():
    relabel = ExpertRelabel(EXPERT, executed_key="executed_action")
    batch = collect(relabel)
    assert batch.numel() == 40 and relabel.labels == 40
    torch.testing.assert_close(batch["action"], -(batch["observation"] @ K.T), rtol=0, atol=0)
    assert not torch.equal(batch["executed_action"], batch["action"])  # the random actions, kept aside
    # the executed actions drove the dynamics: x' = A x + B u_executed + w, with small noise w
    A, B = torch.tensor([[1.0, 0.1], [0.0, 1.0]]), torch.tensor([[0.0], [0.1]])
    pred = batch["observation"] @ A.T + batch["executed_action"] @ B.T
    assert (batch["next", "observation"] - pred).abs().max() < 0.5
    relabel.reset_count()
    assert relabel.labels == 0


def test_relabel_accepts_plain_callables():
    def expert_td(td):  # a callable on TensorDicts returning a TensorDict
        return td.set("action", -(td["observation"] @ K.T))

    def expert_tensor(td):  # ... or the action tensor itself
        return -(td["observation"] @ K.T)

    td = TensorDict({"observation": torch.randn(3, 5, 2), "action": torch.zeros(3, 5, 1)}, [3, 5])
    for expert in (expert_td, expert_tensor):
        out = ExpertRelabel(expert, label_key="expert_action")(td.clone())
        torch.testing.assert_close(out["expert_action"], -(td["observation"] @ K.T))
        assert (out["action"] == 0).all()


def test_expert_errors_name_the_fix():
    td = TensorDict({"observation": torch.randn(4, 2)}, [4])
    with pytest.raises(KeyError, match="did not write"):
        expert_action(lambda t: t, td)
    with pytest.raises(ValueError, match="batched"):
        expert_action(lambda t: torch.zeros(1), td)
    with pytest.raises(TypeError, match="callable"):
        ExpertRelabel(3)
