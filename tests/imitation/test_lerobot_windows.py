"""Temporal windows (delta_timestamps) equal lerobot 0.4.4's LeRobotDataset on the datasets it wrote, and the
dataset statistics equal lerobot's aggregation of its per-episode statistics (both quantile rules recognised).

The window reference outputs in tests/data/lerobot_windows were dumped by lerobot itself (make_reference.py there,
run in a separate venv); these tests need only rlblocks.
"""

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from rlblocks.imitation.lerobot import load_lerobot
from rlblocks.imitation.lerobot.format import feature_to_key
from rlblocks.imitation.lerobot.stats import (
    aggregate_stats,
    read_episode_stats,
    read_stats,
    stats_quantile_aggregation,
)
from rlblocks.imitation.lerobot.windows import delta_indices, pad_key, window_rows

REF = Path(__file__).resolve().parents[1] / "data" / "lerobot_windows"
CASES = json.loads((REF / "cases.json").read_text())


def _load(lr, case, tmp_path, storage, **kwargs):
    return load_lerobot(lr.data / case["dataset"], episodes=case["episodes"], delta_timestamps=case["delta_timestamps"],
                        video=False, storage=storage, cache_dir=tmp_path, progress=False, **kwargs)


def test_reference_made_by_lerobot():
    assert CASES["lerobot"] == "0.4.4"
    assert set(CASES["cases"]) == {"reach", "reach_subset", "pusht_video"}


@pytest.mark.parametrize("storage", ["memory", "memmap"])
@pytest.mark.parametrize("name", ["reach", "reach_subset", "pusht_video"])
def test_windows_equal_lerobot(lr, tmp_path, name, storage):
    case = CASES["cases"][name]
    ref = np.load(REF / f"{name}.npz")
    rb = _load(lr, case, tmp_path, storage)
    got = rb[torch.as_tensor(ref["rows"])]
    np.testing.assert_array_equal(got["dataset_index"].numpy(), ref["index"])
    np.testing.assert_array_equal(got["episode"].numpy(), ref["episode_index"])
    np.testing.assert_array_equal(got["frame"].numpy(), ref["frame_index"])
    for feature, offsets in case["delta_timestamps"].items():
        key = feature_to_key(feature)
        values, pads = got.get(key).numpy(), got.get(pad_key(key)).numpy()
        # lerobot drops the trailing 1 of shape-[1] features (next.reward); the stored layout keeps it
        stored = tuple(rb.meta.features[feature]["shape"])
        assert values.shape == (len(ref["rows"]), len(offsets), *stored)
        np.testing.assert_array_equal(values.reshape(ref[feature].shape), ref[feature])
        np.testing.assert_array_equal(pads, ref[f"{feature}_is_pad"])
    # the reference covers both edges: padding before the first and after the last frame of an episode
    assert ref["action_is_pad"][:, -1].any() and ref["observation.state_is_pad"][:, 0].any()


def test_pad_masks_by_hand(reach):
    rb = load_lerobot(reach, delta_timestamps={"action": [-0.08, 0.0, 0.08]}, progress=False)
    td = rb[torch.tensor([0, 1, 49, 50])]  # episode 0: first, second, last frame; episode 1: first frame
    action = load_lerobot(reach, progress=False)[:]["action"]
    assert td["action_is_pad"].tolist() == [[True, False, False], [True, False, False],
                                            [False, False, True], [True, False, False]]
    torch.testing.assert_close(td["action"][0], action[[0, 0, 2]], rtol=0, atol=0)  # clamped to the first frame
    torch.testing.assert_close(td["action"][2], action[[47, 49, 49]], rtol=0, atol=0)  # clamped to the last
    torch.testing.assert_close(td["action"][3], action[[50, 50, 52]], rtol=0, atol=0)  # never episode 0's frames
    single = rb[49]
    assert single["action"].shape == (3, 4) and single["action_is_pad"].tolist() == [False, False, True]


def test_window_rows_by_hand():
    rows, pad = window_rows(torch.tensor([0, 3]), torch.tensor([4, 4]), torch.tensor([10, 10]), [-1, 0, 2])
    assert rows.tolist() == [[10, 10, 12], [12, 13, 13]]
    assert pad.tolist() == [[True, False, False], [False, False, True]]


def test_sampled_windows_equal_indexed_windows(reach):
    rb = load_lerobot(reach, delta_timestamps={"observation.state": [-0.12, -0.04, 0.0], "action": [0.0, 0.04]},
                      batch_size=64, slice_len=8, progress=False)
    torch.manual_seed(0)
    batch = rb.sample()
    index = batch["index"].reshape(-1)  # the storage rows sampled
    again = rb[index]
    for key in [("observation", "state"), ("observation", "state_is_pad"), "action", "action_is_pad"]:
        assert torch.equal(batch.get(key), again.get(key))
    assert batch["observation", "state"].shape == (64, 3, 13)
    # the last offset, 0, is the sampled frame itself
    plain = load_lerobot(reach, progress=False)[index]
    assert torch.equal(batch["observation", "state"][:, -1], plain["observation", "state"])


@pytest.mark.parametrize("fps", ["10", "25"])
def test_tolerance_as_lerobot(fps):
    for probe, accepted in CASES["tolerance"][fps].items():
        offset = float(probe)
        if accepted:
            assert delta_indices({"k": [offset]}, int(fps)) == {"k": [round(offset * int(fps))]}
        else:
            with pytest.raises(ValueError, match=rf"not multiples of 1/{fps} s .*within 0\.0001 s; use whole frames"):
                delta_indices({"k": [offset]}, int(fps))


def test_off_grid_offset_refused_at_load(reach):
    with pytest.raises(ValueError, match=r"\{'action': \[0\.1\]\} are not multiples of 1/25 s.*\[0\.08\]"):
        load_lerobot(reach, delta_timestamps={"action": [0.0, 0.1]})


@pytest.mark.parametrize(("windows", "error", "pattern"), [
    ({"observation.stat": [0.0]}, KeyError, r"'observation\.stat', which is not a loaded feature .*'observation\.st"),
    ({"action": []}, ValueError, r"delta_timestamps\['action'\] must be a non-empty list"),
    ({"action": 0.0}, ValueError, r"delta_timestamps\['action'\] must be a non-empty list"),
    ({"action": [float("nan")]}, ValueError, r"holds \[nan\], not finite numbers of seconds"),
    ({}, ValueError, r"must be a non-empty dict"),
    ({"next.done": [0.0]}, ValueError, r"next\.done is stored as \('next', 'terminated'"),
])
def test_bad_windows(reach, windows, error, pattern):
    with pytest.raises(error, match=pattern):
        load_lerobot(reach, delta_timestamps=windows)


def test_video_windows_are_decoded(pusht):
    # frames checked pixel for pixel against a full decode in test_lerobot_video_cache.py
    got = load_lerobot(pusht, delta_timestamps={"observation.image": [-0.1, 0.0]}, progress=False)[torch.tensor([0, 1])]
    assert got["observation", "image"].shape == (2, 2, 3, 96, 96)
    assert got["observation", "image_is_pad"].tolist() == [[True, False], [False, False]]
    torch.testing.assert_close(got["observation", "image"][1, 0], got["observation", "image"][0, 1], rtol=0, atol=0)


def test_windows_with_capacity_refused(reach):
    with pytest.raises(ValueError, match="delta_timestamps with capacity"):
        load_lerobot(reach, delta_timestamps={"action": [0.0]}, capacity=5000)


def test_windows_with_key_map(reach):
    case = CASES["cases"]["reach"]
    ref = np.load(REF / "reach.npz")
    rb = load_lerobot(reach, key_map={"observation.state": "observation"},
                      delta_timestamps={"observation.state": case["delta_timestamps"]["observation.state"]})
    got = rb[torch.as_tensor(ref["rows"])]
    np.testing.assert_array_equal(got["observation"].numpy(), ref["observation.state"])
    np.testing.assert_array_equal(got["observation_is_pad"].numpy(), ref["observation.state_is_pad"])


# --- statistics: quantiles as lerobot aggregates them over episodes ---------------------------------------------------

@pytest.mark.parametrize("name", ["reach", "pusht_video"])
def test_stats_json_is_lerobot_aggregate_of_episode_stats(lr, name):
    root = lr.data / name
    stored = read_stats(root, "v3.0")
    again = aggregate_stats(read_episode_stats(root, "v3.0"))  # the weighted mean, what lerobot 0.4.4 wrote
    assert set(again) == set(stored)
    for feature, stats in stored.items():
        assert set(stats) == set(again[feature]) and {"q01", "q50", "q99"} <= set(stats)
        for stat, value in stats.items():
            # lerobot aggregates episode by episode (stats.json after each save_episode): equal up to rounding
            np.testing.assert_allclose(again[feature][stat], value, rtol=1e-7, atol=1e-12, err_msg=f"{feature} {stat}")
    assert stats_quantile_aggregation(root, "v3.0") == "weighted_mean"
    assert load_lerobot(root, video=False, progress=False).meta.quantile_aggregation() == "weighted_mean"


def test_envelope_aggregation_by_hand():
    one = {"x": {"min": np.array([0.0]), "max": np.array([9.0]), "mean": np.array([1.0]), "std": np.array([1.0]),
                 "count": np.array([1]), "q01": np.array([1.0]), "q50": np.array([4.0]), "q99": np.array([8.0])}}
    two = {"x": {**one["x"], "count": np.array([3]), "q01": np.array([3.0]), "q50": np.array([2.0]),
                 "q99": np.array([6.0])}}
    env = aggregate_stats([one, two], quantiles="envelope")["x"]
    assert (env["q01"].tolist(), env["q50"].tolist(), env["q99"].tolist()) == ([1.0], [2.0], [8.0])
    mean = aggregate_stats([one, two])["x"]
    assert (mean["q01"].tolist(), mean["q50"].tolist(), mean["q99"].tolist()) == ([2.5], [2.5], [6.5])
    with pytest.raises(ValueError, match=r"quantiles must be one of \('weighted_mean', 'envelope'\), got 'max'"):
        aggregate_stats([one], quantiles="max")


def _write_stats(root, stats):
    (root / "meta" / "stats.json").write_text(json.dumps(
        {k: {s: np.asarray(v).tolist() for s, v in d.items()} for k, d in stats.items()}))


def test_which_aggregation_a_file_holds(copy_of):
    root = copy_of("reach")
    episodes = read_episode_stats(root, "v3.0")
    assert len(episodes) == 20 and set(episodes[0]) >= {"observation.state", "action"}
    _write_stats(root, aggregate_stats(episodes, quantiles="envelope"))  # as lerobot's main branch writes them
    assert stats_quantile_aggregation(root, "v3.0") == "envelope"
    edited = aggregate_stats(episodes)
    edited["action"]["q90"] = edited["action"]["q90"] + 0.01
    _write_stats(root, edited)
    assert stats_quantile_aggregation(root, "v3.0") == "other"
    _write_stats(root, {k: {s: v for s, v in d.items() if not s.startswith("q")}
                        for k, d in aggregate_stats(episodes).items()})
    assert stats_quantile_aggregation(root, "v3.0") == "none"
    (root / "meta" / "stats.json").unlink()
    assert stats_quantile_aggregation(root, "v3.0") == "none"


def test_one_episode_holds_either(tmp_path):
    stats = {"x": {"min": [0.0], "max": [1.0], "mean": [0.5], "std": [0.1], "count": [10], "q10": [0.2], "q90": [0.8]}}
    (tmp_path / "meta").mkdir()
    (tmp_path / "meta" / "episodes_stats.jsonl").write_text(json.dumps({"episode_index": 0, "stats": stats}) + "\n")
    (tmp_path / "meta" / "stats.json").write_text(json.dumps(stats))
    assert stats_quantile_aggregation(tmp_path, "v2.1") == "either"
    (tmp_path / "meta" / "episodes_stats.jsonl").unlink()
    assert stats_quantile_aggregation(tmp_path, "v2.0") == "unknown"


def test_windows_beside_decoded_video(pusht):
    case = CASES["cases"]["pusht_video"]
    ref = np.load(REF / "pusht_video.npz")
    rb = load_lerobot(pusht, delta_timestamps={"action": case["delta_timestamps"]["action"]}, progress=False)
    got = rb[torch.as_tensor(ref["rows"][:3])]
    assert got["observation", "image"].shape == (3, 3, 96, 96)  # the frame itself, decoded as without windows
    np.testing.assert_array_equal(got["action"].numpy(), ref["action"][:3])
    np.testing.assert_array_equal(got["action_is_pad"].numpy(), ref["action_is_pad"][:3])
