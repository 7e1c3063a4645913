"""Strict LeRobot reading: damaged or inconsistent datasets fail naming the file, the feature and the fix.

Every test damages a copy of a dataset lerobot wrote, then checks the error type, its message, and that the
reader wrote nothing into the dataset folder (the bytes of every file are unchanged).
"""

import hashlib
import json
import sys
import types

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from rlblocks.imitation.lerobot import LeRobotFormatError, load_lerobot, stats_transform
from rlblocks.imitation.lerobot.format import UNFINISHED_MARKER, UnfinishedWriteError

DATA_FILE = "data/chunk-000/file-000.parquet"
EPISODES_FILE = "meta/episodes/chunk-000/file-000.parquet"
VIDEO_FILE = "videos/observation.image/chunk-000/file-000.mp4"


def _snapshot(root) -> dict:
    """Every file under root (hidden ones included) -> sha256 of its bytes."""
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def _fails(root, error, pattern, call=None):
    """``call()`` (default ``load_lerobot(root)``) raises ``error`` matching ``pattern`` and leaves root unchanged."""
    before = _snapshot(root)
    with pytest.raises(error, match=pattern) as info:
        (call or (lambda: load_lerobot(root)))()
    assert _snapshot(root) == before
    return str(info.value)


def _edit_column(root, name, edit, path=DATA_FILE):
    """Rewrite one column of a parquet file with ``edit(values)`` applied in place, keeping its arrow type."""
    table = pq.read_table(root / path)
    field = table.schema.field(name)
    values = np.asarray(table[name].to_pylist())
    edit(values)
    if pa.types.is_fixed_size_list(field.type):
        column = pa.FixedSizeListArray.from_arrays(pa.array(values.reshape(-1), field.type.value_type),
                                                   field.type.list_size)
    else:
        column = pa.array(values, field.type)
    pq.write_table(table.set_column(table.schema.get_field_index(name), field, column), root / path)


# --- declared dtype vs stored dtype ---------------------------------------------------------------------------------

@pytest.mark.parametrize(("name", "declared"), [("action", "int64"), ("observation.state", "bool"),
                                                ("next.reward", "float64"), ("frame_index", "int32")])
def test_declared_dtype_differs_from_stored(copy_of, lr, name, declared):
    root = copy_of("reach")
    stored = "int64" if name == "frame_index" else "float32"
    lr.edit_info(root, lambda info: info["features"][name].update(dtype=declared))
    msg = _fails(root, LeRobotFormatError, rf"file-000\.parquet.*column '{name}' is stored as {stored} but "
                                           rf"meta/info\.json declares dtype '{declared}'")
    assert f"correct the feature's dtype in meta/info.json to '{stored}'" in msg


# --- NaN and inf in any float feature -------------------------------------------------------------------------------

@pytest.mark.parametrize(("name", "row", "bad", "word"), [
    ("observation.state", 123, np.inf, "inf"),
    ("action", 999, -np.inf, "inf"),
    ("next.reward", 0, np.nan, "NaN"),
    ("timestamp", 517, np.nan, "NaN"),
])
def test_non_finite_float_named_with_episode_and_frame(copy_of, name, row, bad, word):
    root = copy_of("reach")

    def damage(values):
        values.reshape(len(values), -1)[row, -1] = bad

    _edit_column(root, name, damage)
    episode, frame = divmod(row, 50)  # reach: 20 episodes of 50 frames, stored in order
    _fails(root, LeRobotFormatError, rf"file-000\.parquet: {word} in '{name}' at episode {episode}, frame {frame}; "
                                     r"drop that episode \(episodes=\[\.\.\.\]\) or clean the data")
    others = [e for e in range(20) if e != episode]
    assert len(load_lerobot(root, episodes=others)) == 950  # the rest of the data stays usable


# --- totals, duplicate frames, task_index ---------------------------------------------------------------------------

def test_episode_index_lists_half_the_episodes(copy_of):
    root = copy_of("reach")
    table = pq.read_table(root / EPISODES_FILE)
    pq.write_table(table.slice(0, 10), root / EPISODES_FILE)
    _fails(root, LeRobotFormatError, r"info\.json says total_episodes=20, total_frames=1000 but .*meta/episodes lists "
                                     r"10 episodes of 500 frames.*re-download")


def test_data_holds_episodes_the_index_does_not_list(copy_of, lr):
    root = copy_of("reach")
    table = pq.read_table(root / EPISODES_FILE)
    pq.write_table(table.slice(0, 10), root / EPISODES_FILE)
    lr.edit_info(root, lambda info: info.update(total_episodes=10, total_frames=500))  # the totals agree, the data not
    _fails(root, LeRobotFormatError, r"file-000\.parquet holds frames of episodes \[10, 11, .*\] that the episode "
                                     r"index \(meta/episodes\) does not list")


def test_data_file_the_index_does_not_list(copy_of):
    root = copy_of("reach")
    (root / "data" / "chunk-000" / "file-001.parquet").write_bytes((root / DATA_FILE).read_bytes())
    _fails(root, LeRobotFormatError, r"file-001\.parquet'\]: data files that .*meta/episodes does not list")


@pytest.mark.parametrize(("field", "value"), [("total_frames", 999), ("total_episodes", 21)])
def test_info_totals_disagree_with_index(copy_of, lr, field, value):
    root = copy_of("reach")
    lr.edit_info(root, lambda info: info.update({field: value}))
    _fails(root, LeRobotFormatError, rf"info\.json says .*{field}={value}.* lists 20 episodes of 1000 frames")


def test_duplicate_frame_index(copy_of):
    root = copy_of("reach")
    _edit_column(root, "frame_index", lambda f: f.__setitem__(105, 4))  # episode 2 frames 0..4, 4, 6, ...
    _fails(root, LeRobotFormatError, r"file-000\.parquet: frame_index 4 appears twice in episode 2; .*episodes=")


def test_frame_index_gap(copy_of):
    root = copy_of("reach")
    _edit_column(root, "frame_index", lambda f: f.__setitem__(slice(75, 100), f[75:100] + 1))
    _fails(root, LeRobotFormatError, r"frame_index jumps from 24 to 26 in episode 1")


@pytest.mark.parametrize("task", [1, -1])
def test_task_index_out_of_range(copy_of, task):
    root = copy_of("reach")
    _edit_column(root, "task_index", lambda t: t.__setitem__(130, task))
    _fails(root, LeRobotFormatError, rf"file-000\.parquet: task_index {task} at episode 2, frame 30 is not in the "
                                     r"task list \(meta/tasks holds 1 tasks, 0\.\.0\); add the task")


@pytest.mark.parametrize("fps", [0, -25, "25", None, True, float("nan")])
def test_fps_not_a_positive_number(copy_of, lr, fps):
    root = copy_of("reach")
    lr.edit_info(root, lambda info: info.update(fps=fps))
    _fails(root, LeRobotFormatError, rf"info\.json: fps is {repr(fps)}, not a positive number; set it")


# --- truncated or corrupt files, missing fields and columns ----------------------------------------------------------

@pytest.mark.parametrize("path", [DATA_FILE, EPISODES_FILE, "meta/tasks.parquet"])
def test_truncated_parquet(copy_of, path):
    root = copy_of("reach")
    data = (root / path).read_bytes()
    (root / path).write_bytes(data[: len(data) // 2])
    _fails(root, LeRobotFormatError, rf"{path}: not a readable parquet file .*truncated or corrupt: re-download the "
                                     r"dataset, or re-record it")


def test_corrupt_parquet_body(copy_of):
    root = copy_of("reach")
    data = bytearray((root / DATA_FILE).read_bytes())
    data[4:4000] = bytes(3996)  # the footer (schema) is intact, the pages are not
    (root / DATA_FILE).write_bytes(bytes(data))
    _fails(root, LeRobotFormatError, rf"{DATA_FILE}: not a readable parquet file .*re-download")


@pytest.mark.parametrize("path", ["meta/info.json", "meta/stats.json"])
def test_truncated_json(copy_of, path):
    root = copy_of("reach")
    text = (root / path).read_text()
    (root / path).write_text(text[: len(text) // 2])
    _fails(root, LeRobotFormatError, rf"{path} is not valid JSON .*truncated or corrupt; re-download")


def test_truncated_jsonl_names_the_line(copy_of, tmp_path):
    root = copy_of("reach")
    info = json.loads((root / "meta" / "info.json").read_text())
    info.update(codebase_version="v2.1", data_path="data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet")
    (root / "meta" / "info.json").write_text(json.dumps(info))
    (root / "meta" / "episodes.jsonl").write_text('{"episode_index": 0, "length": 50}\n{"episode_index": 1, "le\n')
    _fails(root, LeRobotFormatError, r"episodes\.jsonl, line 2: not valid JSON .*re-download")


@pytest.mark.parametrize("column", ["data/file_index", "length", "episode_index"])
def test_episode_index_lacks_a_column(copy_of, column):
    root = copy_of("reach")
    pq.write_table(pq.read_table(root / EPISODES_FILE).drop_columns([column]), root / EPISODES_FILE)
    _fails(root, LeRobotFormatError, rf"{EPISODES_FILE} lacks the episode columns \['{column}'\]")


def test_episode_index_lacks_video_columns(copy_of):
    root = copy_of("pusht_video")
    column = "videos/observation.image/from_timestamp"
    pq.write_table(pq.read_table(root / EPISODES_FILE).drop_columns([column]), root / EPISODES_FILE)
    _fails(root, LeRobotFormatError, rf"lacks the episode columns \['{column}'\]")
    assert len(load_lerobot(root, video=False)) == 160


def test_episode_listed_twice(copy_of, lr):
    root = copy_of("reach")
    table = pq.read_table(root / EPISODES_FILE)
    pq.write_table(pa.concat_tables([table, table.slice(3, 1)]), root / EPISODES_FILE)
    lr.edit_info(root, lambda info: info.update(total_episodes=21, total_frames=1050))
    _fails(root, LeRobotFormatError, r"episodes \[3\] are listed more than once")


@pytest.mark.parametrize("field", ["data_path", "total_frames", "total_episodes", "features"])
def test_info_without_a_field(copy_of, lr, field):
    root = copy_of("reach")
    lr.edit_info(root, lambda info: info.pop(field))
    _fails(root, LeRobotFormatError, rf"info\.json has no '{field}' field; .*restore it")


def test_feature_without_dtype(copy_of, lr):
    root = copy_of("reach")
    lr.edit_info(root, lambda info: info["features"]["action"].pop("dtype"))
    _fails(root, LeRobotFormatError, r"info\.json: feature 'action' needs a 'dtype' and a 'shape' list")


def test_video_feature_without_video_path(copy_of, lr):
    root = copy_of("pusht_video")
    lr.edit_info(root, lambda info: info.update(video_path=None))
    _fails(root, LeRobotFormatError, r"video features \['observation\.image'\] but video_path is None.*video=False")


# --- statistics -----------------------------------------------------------------------------------------------------

def test_stats_transform_without_stats_json(copy_of):
    root = copy_of("reach")
    (root / "meta" / "stats.json").unlink()
    rb = load_lerobot(root)  # the frames load; only normalising needs the statistics
    msg = _fails(root, LeRobotFormatError, r"meta/stats\.json not found: the dataset has no statistics",
                 lambda: stats_transform(rb.meta))
    assert "episode_stats" in msg and "aggregate_stats" in msg and "LeRobotWriter" in msg


@pytest.mark.parametrize(("drop", "features"), [("observation.state", None), ("action", ["action"])])
def test_stats_json_lacks_a_feature(copy_of, drop, features):
    root = copy_of("reach")
    path = root / "meta" / "stats.json"
    stats = json.loads(path.read_text())
    del stats[drop]
    path.write_text(json.dumps(stats))
    rb = load_lerobot(root)
    _fails(root, KeyError, rf"stats\.json has no statistics for '{drop}'.*features=\[\.\.\.\]",
           lambda: stats_transform(rb.meta, features))


def test_stats_lack_the_mode_statistics(reach):
    stats = {"observation.state": {"min": np.zeros(13), "max": np.ones(13)}}
    with pytest.raises(KeyError, match=r"'observation\.state' lack \['mean', 'std'\] \(mode='mean_std'\)"):
        stats_transform(stats)
    assert len(stats_transform(stats, mode="min_max")) == 1


# --- video ----------------------------------------------------------------------------------------------------------

def test_truncated_video_named_at_load(copy_of):
    root = copy_of("pusht_video")
    data = (root / VIDEO_FILE).read_bytes()
    (root / VIDEO_FILE).write_bytes(data[: len(data) - 1000])
    msg = _fails(root, LeRobotFormatError, rf"{VIDEO_FILE}: its 'mdat' box ends at byte \d+, past the end "
                                           r"\(\d+\) \(video 'observation\.image', episode 0\); the file is truncated")
    assert "video=False" in msg and "re-download" in msg
    assert len(load_lerobot(root, video=False)) == 160


def test_corrupt_video_named_at_first_decode(copy_of):
    pytest.importorskip("av")
    root = copy_of("pusht_video")
    data = bytearray((root / VIDEO_FILE).read_bytes())
    data[4000:24000] = bytes(20000)  # inside the mdat box: the file keeps its size and structure
    (root / VIDEO_FILE).write_bytes(bytes(data))
    rb = load_lerobot(root)
    msg = _fails(root, LeRobotFormatError, rf"video \('observation', 'image'\) of episodes \[0, 1, 2, 3\]: .*"
                                           rf"{VIDEO_FILE}: PyAV cannot decode it", lambda: rb[:])
    assert "video=False" in msg and "re-download" in msg.lower()


# --- where the dataset is --------------------------------------------------------------------------------------------

def _fake_hub(monkeypatch, tmp_path, error):
    def snapshot_download(**kwargs):
        raise error

    monkeypatch.setenv("HF_LEROBOT_HOME", str(tmp_path / "cache"))
    monkeypatch.delenv("HF_HUB_OFFLINE", raising=False)
    monkeypatch.setitem(sys.modules, "huggingface_hub", types.SimpleNamespace(snapshot_download=snapshot_download))
    monkeypatch.chdir(tmp_path)


def test_repo_id_not_on_the_hub(tmp_path, monkeypatch):
    repository_not_found = type("RepositoryNotFoundError", (Exception,), {})
    _fake_hub(monkeypatch, tmp_path, repository_not_found("404 Client Error: Repository Not Found"))
    msg = _fails(tmp_path, FileNotFoundError, r"'someone/nothing' was tried as a local folder \(.*someone/nothing: "
                                              r"does not exist.*\) and as a hub dataset repo id: the hub has no such",
                 lambda: load_lerobot("someone/nothing"))
    assert "check the spelling" in msg and "404" in msg


def test_repo_id_while_offline(tmp_path, monkeypatch):
    offline = type("LocalEntryNotFoundError", (FileNotFoundError,), {})
    _fake_hub(monkeypatch, tmp_path, offline("cannot find the requested files in the local cache"))
    _fails(tmp_path, FileNotFoundError, r"tried as a local folder .* and as a hub dataset repo id: offline "
                                        r"\(HF_HUB_OFFLINE or no network\) and not in the hub cache",
           lambda: load_lerobot("someone/nothing"))


def test_repo_id_without_hub_package_names_both_tries(tmp_path, monkeypatch):
    monkeypatch.setenv("HF_LEROBOT_HOME", str(tmp_path / "cache"))
    monkeypatch.setitem(sys.modules, "huggingface_hub", None)
    monkeypatch.chdir(tmp_path)
    _fails(tmp_path, ImportError, r"tried as a local folder .* and as a hub dataset repo id: huggingface_hub is not "
                                  r"installed", lambda: load_lerobot("someone/nothing"))


# --- an unfinished write --------------------------------------------------------------------------------------------

@pytest.mark.parametrize(("marker", "fps"), [({}, "<fps>"), ({"fps": 25}, "25")])
def test_unfinished_write(copy_of, marker, fps):
    root = copy_of("reach")
    (root / UNFINISHED_MARKER).write_text(json.dumps(marker))
    msg = _fails(root, UnfinishedWriteError, rf"unfinished write at {root} \(a LeRobotWriter was interrupted")
    assert f"LeRobotWriter({str(root)!r}, fps={fps}, resume=True) and call finalize()" in msg
    assert "`rlblocks run record --resume true`" in msg and "delete the folder" in msg
    assert isinstance(UnfinishedWriteError("x"), LeRobotFormatError)


def test_unfinished_write_before_any_metadata(tmp_path):
    root = tmp_path / "partial"
    (root / "data").mkdir(parents=True)
    (root / UNFINISHED_MARKER).write_text("{}")
    _fails(root, UnfinishedWriteError, r"unfinished write at .*partial.*resume=True")
