"""Shared count tables across processes: spawn/forkserver children count into the parent's table, a missing file is
an error (never a fresh all-zero table), the owner's file goes when the owner is garbage collected, exits or is
killed, copies never remove it, deepcopy is independent, and shared counts refuse to leave the CPU."""

import copy
import gc
import multiprocessing as mp
import os
import pickle
import re
import signal
import subprocess
import sys
import time

import cloudpickle
import pytest
import torch

from rlblocks.modules.bonuses import CountBonus, HashCountBonus


def _count_in_child(bonus, hashed, obs):
    bonus.update(torch.tensor([1, 1, 2]))
    hashed.update(obs)


def _wait_gone(path, timeout=10.0):
    deadline = time.monotonic() + timeout
    while os.path.exists(path) and time.monotonic() < deadline:
        time.sleep(0.05)
    return not os.path.exists(path)


def test_a_spawned_child_counts_into_the_parents_table_and_leaves_the_file():
    bonus = CountBonus(4).share_memory()
    # the bound method carries the table (and keeps the child from importing this test module)
    proc = mp.get_context("spawn").Process(target=bonus.update, args=(torch.tensor([1, 1, 2]),))
    proc.start()
    proc.join(timeout=120)
    assert proc.exitcode == 0
    assert bonus.counts.tolist() == [0, 2, 1, 0]
    # the child's normal exit (atexit finalizers run in a spawned interpreter) removed nothing
    assert os.path.exists(bonus.shared_file)
    again = pickle.loads(pickle.dumps(bonus))
    again.update(torch.tensor([3]))
    assert bonus.counts.tolist() == [0, 2, 1, 1]


@pytest.mark.slow
@pytest.mark.parametrize("method", ["spawn", "forkserver"])
def test_spawn_and_forkserver_children_count_into_both_kinds_of_table(method):
    bonus, hashed = CountBonus(4).share_memory(), HashCountBonus(3, k=4).share_memory()
    obs = torch.randn(5, 3, generator=torch.Generator().manual_seed(0))
    proc = mp.get_context(method).Process(target=_count_in_child, args=(bonus, hashed, obs))
    proc.start()
    proc.join(timeout=120)
    assert proc.exitcode == 0
    assert bonus.counts.tolist() == [0, 2, 1, 0]
    assert torch.equal(hashed.counts, torch.bincount(hashed.code(obs), minlength=hashed.table_size))
    assert os.path.exists(bonus.shared_file) and os.path.exists(hashed.shared_file)


def _drop_inherited(bonus, n):
    for _ in range(n):
        bonus.update(torch.tensor([0, 0]))
    del bonus
    gc.collect()


def test_forked_children_count_through_their_inherited_table_and_leave_the_file():
    """Fork passes the table itself (no pickling): the children count into the parent's memory through it (taking a
    descriptor of their own), and dropping their copy does not remove the parent's file."""
    bonus = CountBonus(2).share_memory()
    path = bonus.shared_file
    procs = [mp.get_context("fork").Process(target=_drop_inherited, args=(bonus, 2000)) for _ in range(2)]
    for proc in procs:
        proc.start()
    for _ in range(2000):
        bonus.update(torch.tensor([1]))
    for proc in procs:
        proc.join(timeout=60)
        assert proc.exitcode == 0
    assert os.path.exists(path)
    assert bonus.counts.tolist() == [8000, 2000]


def test_a_missing_file_is_an_error_not_a_fresh_table():
    bonus = CountBonus(3).share_memory()
    bonus.update(torch.tensor([2]))
    payload, path = pickle.dumps(bonus), bonus.shared_file
    del bonus
    gc.collect()
    assert not os.path.exists(path)  # the owner's garbage collection removed it
    with pytest.raises(FileNotFoundError, match=re.escape(path)) as info:
        pickle.loads(payload)
    assert "exited" in str(info.value) and "state_dict()" in str(info.value)
    assert not os.path.exists(path)  # and loading did not recreate it


def test_a_file_removed_under_a_live_owner_cannot_be_pickled_and_the_owner_keeps_counting():
    bonus = CountBonus(3).share_memory()
    path = bonus.shared_file
    os.unlink(path)  # as if /dev/shm were cleaned
    with pytest.raises(FileNotFoundError, match=re.escape(path)) as info:
        pickle.dumps(bonus)
    assert "was cleaned" in str(info.value) and "state_dict()" in str(info.value)
    assert not os.path.exists(path)
    bonus.update(torch.tensor([0, 0]))  # the owner's memory is still held
    assert bonus.counts.tolist() == [2, 0, 0]


def test_a_file_of_another_shape_is_refused():
    small, big = CountBonus(2).share_memory(), CountBonus(4).share_memory()
    payload, path = pickle.dumps(big), big.shared_file
    del big
    gc.collect()
    os.link(small.shared_file, path)  # big's old name now holds a 2-count table's file
    try:
        with pytest.raises(ValueError, match=re.escape(path) + ".*share_memory"):
            pickle.loads(payload)
    finally:
        os.unlink(path)
    assert small.counts.tolist() == [0, 0]


def test_copies_in_the_owners_process_keep_the_file_until_the_last_one_goes():
    bonus = CountBonus(2).share_memory()
    path = bonus.shared_file
    copy_ = pickle.loads(pickle.dumps(bonus))
    del bonus
    gc.collect()
    assert os.path.exists(path)
    third = cloudpickle.loads(cloudpickle.dumps(copy_))  # still attachable
    third.update(torch.tensor([1]))
    assert copy_.counts.tolist() == [0, 1]
    third.reset_counts()
    assert copy_.counts.tolist() == [0, 0]
    del copy_, third
    gc.collect()
    assert not os.path.exists(path)


_OWNER = """
import sys, time, torch
from rlblocks.modules.bonuses import CountBonus
bonus = CountBonus(5).share_memory()
bonus.update(torch.tensor([1]))
print(bonus.shared_file, flush=True)
if sys.argv[1] == "wait":
    time.sleep(120)
"""


def _run_owners(how: dict) -> None:
    """Start one owner process per entry, end it as told (None: it exits by itself), check its file is removed."""
    procs = {name: subprocess.Popen([sys.executable, "-c", _OWNER, "exit" if sig is None else "wait"],
                                    stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for name, sig in how.items()}
    try:
        paths = {name: proc.stdout.readline().strip() for name, proc in procs.items()}
        for name, sig in how.items():
            assert paths[name].startswith("/"), procs[name].communicate(timeout=30)
            if sig is not None:
                assert os.path.exists(paths[name])
                procs[name].send_signal(sig)
        for name, sig in how.items():
            procs[name].wait(timeout=30)
            assert procs[name].returncode == (0 if sig is None else -sig)
        for name in how:
            assert _wait_gone(paths[name]), f"{name}: {paths[name]} is still there"
    finally:
        for proc in procs.values():
            if proc.poll() is None:
                proc.kill()
            proc.communicate(timeout=30)


def test_the_owners_file_is_removed_when_it_is_sigtermed():
    _run_owners({"sigterm": signal.SIGTERM})


@pytest.mark.slow
def test_the_owners_file_is_removed_when_it_exits_or_is_sigkilled():
    _run_owners({"exit": None, "sigkill": signal.SIGKILL})


def test_deepcopy_is_an_independent_table_with_the_same_counts():
    for shared in (True, False):
        bonus = CountBonus(3)
        if shared:
            bonus.share_memory()
        bonus.update(torch.tensor([0, 2, 2]))
        twin = copy.deepcopy(bonus)
        assert twin.counts.tolist() == [1, 0, 2] and twin.beta == bonus.beta
        assert twin.is_shared_counts == shared
        if shared:
            assert twin.shared_file != bonus.shared_file and os.path.exists(twin.shared_file)
        twin.update(torch.tensor([1]))
        bonus.update(torch.tensor([0]))
        assert bonus.counts.tolist() == [2, 0, 2] and twin.counts.tolist() == [1, 1, 2]
        if shared:  # the copy is shared in its own right
            pickle.loads(pickle.dumps(twin)).update(torch.tensor([1]))
            assert twin.counts.tolist() == [1, 2, 2] and bonus.counts.tolist() == [2, 0, 2]


def test_shared_counts_refuse_to_leave_the_cpu():
    bonus = CountBonus(3).share_memory()
    with pytest.raises(RuntimeError, match="stay in CPU memory.*load_state_dict"):
        bonus.to("meta")
    assert bonus.counts.device.type == "cpu"
    pickle.loads(pickle.dumps(bonus)).update(torch.tensor([1]))
    assert bonus.counts.tolist() == [0, 1, 0]  # still shared
    assert bonus.to("cpu") is bonus and bonus.to(torch.float64).counts.dtype == torch.long
    with pytest.raises(RuntimeError, match="before moving to a GPU"):
        CountBonus(3).to("meta").share_memory()
