"""bench/irl_peer_pointmaze.py's export side (no peer venv): LeRobot v3 demos read with load_lerobot round-trip
exactly through the .npz the peer reads (lerobot 0.4.4's reach dataset; the recipe's own PointMaze recording under
-m slow); bad input stops with the fix named."""

import glob
import importlib.util
import json
import pathlib
from types import SimpleNamespace

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

BENCH = pathlib.Path(__file__).resolve().parents[2] / "bench" / "irl_peer_pointmaze.py"


@pytest.fixture(scope="module")
def peer():
    spec = importlib.util.spec_from_file_location("_bench_irl_peer_pointmaze", BENCH)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def recorded(peer, tmp_path_factory):
    """Two 12-step episodes recorded by the recipe's own code, as the bench records them."""
    folder = tmp_path_factory.mktemp("seed0")
    args = SimpleNamespace(record_episodes=2, noise=0.1, max_steps=12, eval_episodes=1)
    cfg = peer.recipe_config(0, args)
    return peer, cfg, folder, peer.record_demos_for(cfg, folder)


def check_round_trip(peer, root, path, frames, episodes, obs_dim, act_dim):
    counts = peer.export_demos(root, path)
    d = peer.load_demos(path)
    assert counts == {"frames": frames, "episodes": episodes}
    # reference read another way: the parquet columns themselves, with pyarrow
    table = pq.read_table(sorted(glob.glob(str(root / "data" / "*" / "*.parquet"))))
    state = np.stack(table.column("observation.state").to_numpy(zero_copy_only=False)).astype(np.float32)
    action = np.stack(table.column("action").to_numpy(zero_copy_only=False)).astype(np.float32)
    episode = table.column("episode_index").to_numpy()
    assert d["obs"].dtype == np.float32 and d["obs"].shape == (frames, obs_dim)
    assert d["acts"].shape == (frames, act_dim)
    np.testing.assert_array_equal(d["obs"], state)
    np.testing.assert_array_equal(d["acts"], action)
    np.testing.assert_array_equal(d["episode"], episode)
    last = np.r_[episode[1:] != episode[:-1], True]
    # within an episode the successor is the next frame; LeRobot keeps none for an episode's last frame
    np.testing.assert_array_equal(d["next_obs"][~last], state[1:][~last[:-1]])
    np.testing.assert_array_equal(d["next_obs"][last], state[last])
    np.testing.assert_array_equal(d["dones"], last)


def test_npz_round_trips_the_lerobot_frames_exactly(peer, reach, tmp_path):
    check_round_trip(peer, reach, tmp_path / "demos.npz", frames=1000, episodes=20, obs_dim=13, act_dim=4)


@pytest.mark.slow
def test_npz_round_trips_the_recipes_pointmaze_recording(recorded, tmp_path):
    peer, _, _, root = recorded
    check_round_trip(peer, root, tmp_path / "demos.npz", frames=24, episodes=2, obs_dim=6, act_dim=2)


def test_export_refuses_an_existing_file_and_leaves_it(peer, reach, tmp_path):
    root = reach
    path = tmp_path / "demos.npz"
    path.write_bytes(b"mine")
    with pytest.raises(FileExistsError, match="remove it or export to another path"):
        peer.export_demos(root, path)
    assert path.read_bytes() == b"mine"
    assert [p.name for p in tmp_path.iterdir()] == ["demos.npz"]


def test_load_demos_names_the_missing_array(peer, tmp_path):
    np.savez(tmp_path / "d.npz", obs=np.zeros((2, 6)), acts=np.zeros((2, 2)))
    with pytest.raises(KeyError, match=r"next_obs.*export_demos"):
        peer.load_demos(tmp_path / "d.npz")


@pytest.mark.slow
def test_demos_recorded_with_other_settings_are_refused(recorded):
    peer, cfg, folder, root = recorded
    before = sorted(str(p) for p in root.rglob("*"))
    other = peer.recipe_config(1, SimpleNamespace(record_episodes=2, noise=0.1, max_steps=12, eval_episodes=1))
    with pytest.raises(SystemExit, match="--work-dir"):
        peer.record_demos_for(other, folder)
    assert sorted(str(p) for p in root.rglob("*")) == before
    assert json.loads((folder / "demos.settings.json").read_text())["seed"] == cfg.seed
    assert peer.record_demos_for(cfg, folder) == root  # the same settings reuse it


def test_exported_actor_is_the_clipped_tanh_mlp(peer):
    g = np.random.default_rng(0)
    arrays = {"x_weight0": g.normal(size=(5, 6)).astype(np.float32), "x_bias0": g.normal(size=5).astype(np.float32),
              "x_weight1": g.normal(size=(2, 5)).astype(np.float32) * 3, "x_bias1": g.normal(size=2).astype(np.float32)}
    obs = g.normal(size=(7, 6)).astype(np.float32)
    ref = np.clip(np.tanh(obs @ arrays["x_weight0"].T + arrays["x_bias0"]) @ arrays["x_weight1"].T
                  + arrays["x_bias1"], -1, 1)
    with torch.no_grad():
        out = peer.actor_from(arrays, "x").module(torch.from_numpy(obs)).numpy()
    np.testing.assert_allclose(out, ref, rtol=1e-5, atol=1e-6)
    assert (np.abs(ref) == 1).any() and (np.abs(ref) < 1).any()  # both the clip and the linear range are exercised
