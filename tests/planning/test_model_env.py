"""ModelEnv: its step is the model's prediction exactly (and gymnasium's Pendulum-v1 step with the true dynamics),
TorchRL's CEMPlanner on it beats zero and random actions on the model's own return, and (slow) CEM-MPC with a learned
model scores on the real Pendulum-v1 as CEM with the true dynamics does, far above random torques."""

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from rlblocks.envs.control import LinearQuadraticEnv, angle_normalize, pendulum_cost, pendulum_dynamics
from rlblocks.planning.learned_model import DynamicsModel, collect_transitions, fit_dynamics
from rlblocks.planning.model_env import ModelEnv, cem_planner, pendulum_observation, pendulum_state


def gym_pendulum():
    from torchrl.envs import GymEnv

    return GymEnv("Pendulum-v1")


def pendulum_model_env(dynamics, real=None):
    return ModelEnv(dynamics, pendulum_cost, env=gym_pendulum() if real is None else real, state_fn=pendulum_state,
                    observation_fn=pendulum_observation)


def starts(env, x0):
    """A reset tensordict of the model env holding the observations of the states x0 [B, 2]."""
    return env.reset(TensorDict({"observation": pendulum_observation(x0)}, batch_size=x0.shape[:1]))


def test_step_equals_the_learned_models_prediction_exactly():
    torch.manual_seed(0)
    model = DynamicsModel(2, 1, hidden=(16,), angle_dims=(0,))  # parameters require grad
    env = pendulum_model_env(model)
    assert not env.batch_locked
    x = torch.stack([torch.linspace(-3, 3, 6), torch.linspace(-5, 5, 6)], -1)
    td = starts(env, x).set("action", torch.linspace(-2, 2, 6).unsqueeze(-1))
    out = env.step(td)["next"]
    with torch.no_grad():
        expected = pendulum_observation(model(x, td["action"]))
    assert torch.equal(out["observation"], expected)
    assert torch.equal(out["reward"], -pendulum_cost(pendulum_state(td["observation"]), td["action"]).unsqueeze(-1))
    assert not out["done"].any() and not out["terminated"].any() and out["done"].shape == (6, 1)
    assert not out["observation"].requires_grad  # planning builds no graph through the model's parameters
    grad_env = ModelEnv(model, pendulum_cost, env=gym_pendulum(), state_fn=pendulum_state,
                        observation_fn=pendulum_observation, differentiable=True)
    assert grad_env.step(td.clone())["next", "observation"].requires_grad
    # batches of any shape step at once (CEM expands over candidates)
    assert env.step(td.unsqueeze(0).expand(3, 6).clone())["next", "observation"].shape == (3, 6, 3)


def test_true_dynamics_step_equals_gymnasiums_pendulum_step():
    real = gym_pendulum()
    env = pendulum_model_env(pendulum_dynamics, real)
    real.set_seed(0)
    td = real.reset()
    for u in (2.0, -1.3, 0.4, -2.0, 1.7):
        td["action"] = torch.tensor([u])
        ours, theirs = env.step(td.clone())["next"], real.step(td.clone())["next"]
        torch.testing.assert_close(ours["observation"], theirs["observation"], atol=1e-5, rtol=0)
        torch.testing.assert_close(ours["reward"], theirs["reward"], atol=1e-5, rtol=0)
        td = theirs.select("observation").update(real.full_done_spec.zero())


def test_state_spec_env_equals_the_linear_quadratic_env():
    # without a real env the observation is the state: a linear model steps like LinearQuadraticEnv
    g = torch.Generator().manual_seed(0)
    A, B = torch.randn(3, 3, generator=g), torch.randn(3, 2, generator=g)
    C, D = torch.eye(3), 0.3 * torch.eye(2)
    lq = LinearQuadraticEnv(A, B, C, D, batch_size=(4,), seed=0)
    env = ModelEnv(lambda x, u: x @ A.mT + u @ B.mT, lambda x, u: (x @ C * x).sum(-1) + (u @ D * u).sum(-1),
                   state_dim=3, action_dim=2, reset_fn=lambda shape: torch.randn(*shape, 3))
    td = lq.reset().set("action", torch.randn(4, 2, generator=g))
    ours, theirs = env.step(td.clone())["next"], lq.step(td.clone())["next"]
    torch.testing.assert_close(ours["observation"], theirs["observation"])
    torch.testing.assert_close(ours["reward"], theirs["reward"])
    rollout = env.rollout(5, cem_planner(env, horizon=3, optim_steps=1, num_candidates=8, top_k=2))
    assert rollout["next", "observation"].shape == (5, 3)


def test_cem_on_the_true_dynamics_beats_zero_and_random_actions():
    torch.manual_seed(0)
    env = pendulum_model_env(pendulum_dynamics)
    # four starts within +-1.5 rad of upright that fall without torque, two further down
    x0 = torch.tensor([[1.5, 0.0], [-1.5, 0.0], [1.0, 1.0], [-1.0, -1.0], [2.0, -1.0], [-2.0, 1.0]])
    td = starts(env, x0)
    planner = cem_planner(env, horizon=15, optim_steps=3, num_candidates=64, top_k=8)
    policies = {"cem": planner, "zero": TensorDictModule(lambda obs: torch.zeros(*obs.shape[:-1], 1), ["observation"],
                                                         ["action"]),
                "random": TensorDictModule(lambda obs: 4 * torch.rand(*obs.shape[:-1], 1) - 2, ["observation"],
                                           ["action"])}
    returns, final = {}, {}
    for name, policy in policies.items():
        rollout = env.rollout(30, policy, tensordict=td.clone(), auto_reset=False)
        returns[name] = rollout["next", "reward"].sum((-2, -1))
        final[name] = angle_normalize(pendulum_state(rollout["next", "observation"][:, -1])[:, 0])
        # the rollout's return is the model's own cost of the actions taken
        x = x0.clone()
        cost = torch.zeros(6)
        for t in range(30):
            cost += pendulum_cost(x, rollout["action"][:, t])
            x = pendulum_dynamics(x, rollout["action"][:, t])
        torch.testing.assert_close(-returns[name], cost, atol=1e-3, rtol=1e-5)
    for other in ("zero", "random"):
        assert returns["cem"].sum() > 0.75 * returns[other].sum(), returns  # costs at least 25% lower
        assert (returns["cem"] >= returns[other] - 1.0).all(), returns
    assert (final["cem"][:4].abs() < 0.3).all() and (final["zero"][:4].abs() > 2.0).all(), final


def test_argument_errors():
    env = pendulum_model_env(pendulum_dynamics)
    with pytest.raises(ValueError, match="top_k"):
        cem_planner(env, horizon=5, top_k=1)
    with pytest.raises(ValueError, match="state_dim"):
        ModelEnv(pendulum_dynamics, pendulum_cost, state_dim=2)
    with pytest.raises(ValueError, match="observation_key"):
        ModelEnv(pendulum_dynamics, pendulum_cost, env=gym_pendulum(), observation_key="pixels")
    wide = ModelEnv(pendulum_dynamics, pendulum_cost, state_dim=2, action_dim=1, u_min=-100.0, u_max=100.0)
    with pytest.warns(UserWarning, match="rescale"):
        cem_planner(wide, horizon=5)


@pytest.mark.slow
def test_cem_mpc_on_a_learned_model_scores_like_cem_on_the_true_model_on_gym_pendulum():
    from torchrl.envs import SerialEnv, StepCounter, TransformedEnv
    from torchrl.envs.utils import RandomPolicy

    torch.manual_seed(0)
    data = collect_transitions(lambda: TransformedEnv(gym_pendulum(), StepCounter(50)), frames=4000, seed=0)
    model = DynamicsModel(2, 1, angle_dims=(0,))
    metrics = fit_dynamics(model, data, state_fn=pendulum_state, epochs=30, generator=torch.Generator().manual_seed(0))
    assert (metrics["state_nmse"] < 1e-3).all(), metrics["state_nmse"]
    real = SerialEnv(3, gym_pendulum)
    returns, upright = {}, {}
    for name, dynamics in (("learned", model.requires_grad_(False)), ("true", pendulum_dynamics), ("random", None)):
        torch.manual_seed(1)
        if dynamics is None:
            policy = RandomPolicy(real.action_spec)
        else:
            policy = cem_planner(pendulum_model_env(dynamics, real), horizon=20, optim_steps=4, num_candidates=100,
                                 top_k=10)
        real.set_seed(5)  # the same three initial states for every policy
        rollout = real.rollout(200, policy)  # one full Pendulum-v1 episode
        returns[name] = rollout["next", "reward"].sum((-2, -1))
        upright[name] = pendulum_state(rollout["next", "observation"][:, -20:])[..., 0].abs().amax(-1)
    real.close()
    # both planners swing up and hold; random torques leave the pendulum swinging at the bottom
    assert (upright["learned"] < 0.1).all() and (upright["true"] < 0.1).all(), upright
    assert (upright["random"] > 1.0).all(), upright
    assert returns["learned"].mean() > 0.3 * returns["random"].mean(), returns
    # the learned model plans as well as the true one: per start within 10% of its return (plus 5 for noise)
    assert ((returns["learned"] - returns["true"]).abs() < 0.1 * returns["true"].abs() + 5.0).all(), returns
