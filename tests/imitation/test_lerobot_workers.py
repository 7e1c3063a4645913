"""A memory-mapped LeRobot buffer inside ``MultiSyncCollector`` workers (an env that reads the dataset as it steps,
as a DAgger or BC-with-replay env does): the workers map the cache's files instead of receiving a copy, and read the
frames the parent reads."""

import gc
import hashlib
import json
import os
import pickle
import subprocess
import sys
import textwrap

import cloudpickle
import pytest
import torch
from tensordict import MemoryMappedTensor, TensorDict

from rlblocks.imitation.lerobot import LeRobotWriter, load_lerobot

DIM, EPISODES, T = 50, 50, 1000  # 5 x 10^4 frames x 50 float32: 20 MB of states and next states


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    root = tmp_path_factory.mktemp("workers") / "ds"
    g = torch.Generator().manual_seed(0)
    with LeRobotWriter(root, fps=30, fsync=False) as writer:
        for _ in range(EPISODES):
            writer.add_episode(TensorDict({"observation": torch.randn(T, DIM, generator=g),
                                           "action": torch.randn(T, 2, generator=g)}, batch_size=[T]), task="t")
    return root


def _leaf_bytes(rb) -> int:
    return sum(v.numel() * v.element_size() for v in rb.storage._storage.values(True, True))


_UNPICKLE = textwrap.dedent("""
    import hashlib, json, pickle, sys
    import torch
    import rlblocks.imitation.lerobot  # noqa: F401 (imported before the baseline)

    def anon_kib():
        with open("/proc/self/status") as fh:
            return next(int(line.split()[1]) for line in fh if line.startswith("RssAnon:"))

    data = sys.stdin.buffer.read()
    base = anon_kib()
    rb = pickle.loads(data)
    grown = anon_kib() - base
    td = rb[torch.tensor([int(i) for i in sys.argv[1].split(",")])]
    frames = {str(k): hashlib.sha256(td.get(k).numpy().tobytes()).hexdigest()
              for k in td.keys(True, True) if isinstance(td.get(k), torch.Tensor)}
    print(json.dumps({"anon_kib": grown, "frames": frames}))
""")


def unpickled_elsewhere(rb, rows) -> dict:
    """Unpickle ``rb`` in a fresh interpreter (as a spawned worker does): its private memory growth and the sha256 of
    each field of ``rb[rows]`` there. (Not in this process: a copy's shared counters here can deadlock later forks.)"""
    out = subprocess.run([sys.executable, "-c", _UNPICKLE, ",".join(map(str, rows))], input=pickle.dumps(rb),
                         capture_output=True, timeout=300)
    assert out.returncode == 0, out.stderr.decode()[-3000:]
    return json.loads(out.stdout.decode().strip().splitlines()[-1])


def frame_hashes(td) -> dict:
    return {str(k): hashlib.sha256(td.get(k).numpy().tobytes()).hexdigest()
            for k in td.keys(True, True) if isinstance(td.get(k), torch.Tensor)}


def test_the_memmap_buffer_pickles_as_file_names(tmp_path, synthetic):
    mem = load_lerobot(synthetic, progress=False)
    mm = load_lerobot(synthetic, storage="memmap", cache_dir=tmp_path, progress=False)
    data = _leaf_bytes(mm)
    assert data > 20e6
    assert all(isinstance(v, MemoryMappedTensor) and v.filename.startswith(str(mm.meta.cache))
               for v in mm.storage._storage.values(True, True))
    # what a collector ships to its workers (cloudpickle) and what a DataLoader does (pickle)
    for dumps in (cloudpickle.dumps, pickle.dumps):
        assert len(dumps(mm)) < 200_000 < data < len(dumps(mem))
    rows = [0, 999, 1000, 34_321, 49_999]
    got = unpickled_elsewhere(mm, rows)
    assert got["anon_kib"] * 1024 < data / 10  # unpickling maps, it copies nothing
    assert got["frames"] == frame_hashes(mm[torch.tensor(rows)]) and len(got["frames"]) > 10  # the same frames
    del mem, mm
    gc.collect()  # not left for a later test's forked child to collect


_COLLECT = textwrap.dedent("""
    import json, os, pickle, sys
    import torch
    from torchrl.collectors import MultiSyncCollector
    from torchrl.data import Composite, Unbounded
    from torchrl.envs import EnvBase
    from rlblocks.imitation.lerobot import load_lerobot

    DIM = int(sys.argv[3])
    rb = load_lerobot(sys.argv[1], storage="memmap", cache_dir=sys.argv[2], progress=False)
    entry, n = str(rb.meta.cache), len(rb)


    def anon_kib():
        with open("/proc/self/status") as fh:
            return next(int(line.split()[1]) for line in fh if line.startswith("RssAnon:"))


    def make_env(offset):  # defined in __main__: cloudpickle ships it, and rb, by value to each worker
        class ReplayEnv(EnvBase):
            \"\"\"Steps through the dataset's frames: frame (offset + 7919 t) mod n at its t-th step.\"\"\"

            def __init__(self):
                super().__init__(batch_size=[])
                base = anon_kib()
                self.again = pickle.loads(pickle.dumps(rb))  # a second copy in the worker costs what the first did
                self.copy_kib = anon_kib() - base
                self.observation_spec = Composite(
                    observation=Unbounded((DIM,)), frame_id=Unbounded((), dtype=torch.int64),
                    worker=Composite(pid=Unbounded((), dtype=torch.int64), copy_kib=Unbounded((), dtype=torch.int64),
                                     mapped=Unbounded((), dtype=torch.bool), memmap=Unbounded((), dtype=torch.bool)))
                self.action_spec = Unbounded((1,))
                self.reward_spec = Unbounded((1,))
                self.offset, self.t = offset, 0

            def _frame(self):
                i = (self.offset + 7919 * self.t) % n
                frame = rb[i]  # the buffer the collector shipped
                with open("/proc/self/maps") as fh:
                    mapped = entry in fh.read()
                memmap = all(type(v).__name__ == "MemoryMappedTensor" and v.filename.startswith(entry)
                             for v in rb.storage._storage.values(True, True))
                return self.observation_spec.zero().update({
                    "observation": frame["observation", "state"], "frame_id": torch.tensor(i),
                    "worker": {"pid": torch.tensor(os.getpid()), "copy_kib": torch.tensor(self.copy_kib),
                               "mapped": torch.tensor(mapped), "memmap": torch.tensor(memmap)}})

            def _reset(self, tensordict=None):  # the next episode goes on through the dataset
                return self._frame()

            def _step(self, tensordict):
                self.t += 1
                out = self._frame()
                end = torch.tensor([self.t % 10 == 0])
                out.update({"reward": torch.zeros(1), "done": end, "terminated": torch.tensor([False]),
                            "truncated": end})
                return out

            def _set_seed(self, seed):
                pass

        return ReplayEnv()


    if __name__ == "__main__":
        collector = MultiSyncCollector([make_env] * 2, None, frames_per_batch=40, total_frames=80,
                                       create_env_kwargs=[{"offset": 0}, {"offset": n // 2}])
        try:
            data = torch.cat([b.reshape(-1) for b in collector])
        finally:
            collector.shutdown()
        frames = rb[:]["observation", "state"]
        print(json.dumps({
            "n": len(data), "pids": data["worker", "pid"].unique().tolist(), "parent": os.getpid(),
            "memmap": bool(data["worker", "memmap"].all()), "mapped": bool(data["worker", "mapped"].all()),
            "copy_kib": data["worker", "copy_kib"].max().item(),
            "ids": len(torch.cat([data["frame_id"], data["next", "frame_id"]]).unique()),
            "same": torch.equal(data["observation"], frames[data["frame_id"]]),
            "same_next": torch.equal(data["next", "observation"], frames[data["next", "frame_id"]])}))
""")


@pytest.mark.slow
@pytest.mark.skipif(not os.path.exists("/proc/self/maps"), reason="reads /proc/self/maps")
def test_multisync_collector_workers_share_the_mapping(tmp_path, synthetic):
    """In a fresh interpreter (the collector's threads would otherwise stay in this one and deadlock later forks)."""
    load_lerobot(synthetic, storage="memmap", cache_dir=tmp_path, progress=False)  # the parent's cache, built here
    data = _leaf_bytes(load_lerobot(synthetic, storage="memmap", cache_dir=tmp_path, progress=False))
    out = subprocess.run([sys.executable, "-c", _COLLECT, str(synthetic), str(tmp_path), str(DIM)],
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert got["n"] == 80 and len(got["pids"]) == 2 and got["parent"] not in got["pids"]
    assert got["memmap"] and got["mapped"]  # each worker reads the cache's files, mapped
    assert got["copy_kib"] * 1024 < data / 10  # and holds no copy of the 20 MB of frames
    assert got["ids"] > 40  # the workers read frames all over the dataset
    assert got["same"] and got["same_next"]  # the frames the parent reads
