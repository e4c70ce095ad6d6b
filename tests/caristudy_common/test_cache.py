"""The thread-safe LRU cache of caristudy_common."""
import threading

import pytest

from caristudy_common.cache import LRUCache


def test_least_recently_used_entries_go_first():
    cache = LRUCache(2)
    cache.put("a", 1)
    cache.put("b", 2)
    assert cache.get("a") == 1            # "a" is now the most recent
    cache.put("c", 3)
    assert "b" not in cache and cache.get("a") == 1 and cache.get("c") == 3
    assert len(cache) == 2
    assert cache.get("b", "missing") == "missing"
    with pytest.raises(ValueError, match="size"):
        LRUCache(0)


def test_get_or_build_builds_once_and_stores_none_too():
    cache = LRUCache(None)
    calls = []
    assert cache.get_or_build("k", lambda: calls.append(1)) is None
    assert cache.get_or_build("k", lambda: calls.append(1)) is None
    assert calls == [1]


def test_threads_share_one_value():
    cache = LRUCache(4)
    start = threading.Barrier(8)
    seen = []

    def work():
        start.wait()
        seen.append(cache.get_or_build("key", object))

    threads = [threading.Thread(target=work) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(seen) == 8 and all(v is seen[0] for v in seen)   # the first stored value wins


# ------------------------------------------------------------ the disk cache
_CHILD = """
import os, sys, time
from pathlib import Path
import numpy as np
from caristudy_common.cache import disk_cached_arrays

path, log, go = map(Path, sys.argv[1:4])
while not go.exists():
    time.sleep(0.005)

def build():
    with open(log, "a") as f:
        f.write(f"{os.getpid()}\\n")
    time.sleep(0.5)           # a slow build: the others arrive while it runs
    return {"x": np.arange(200_000, dtype=np.float64) / 7.0}

d = disk_cached_arrays(path, build)
print(float(d["x"].sum()).hex(), d["x"].shape[0])
"""


def test_processes_missing_the_same_key_at_once_build_it_once(tmp_path):
    """Four processes miss one key at the same moment: one builds, the others
    wait for its file (no duplicated work), all read the same complete arrays,
    and no temporary file is left beside the entry."""
    import subprocess
    import sys

    path, log, go = tmp_path / "entry.npz", tmp_path / "builds.log", tmp_path / "go"
    procs = [subprocess.Popen([sys.executable, "-c", _CHILD, str(path), str(log), str(go)],
                              stdout=subprocess.PIPE, text=True) for _ in range(4)]
    go.touch()
    outs = [p.communicate(timeout=120)[0].strip() for p in procs]
    assert [p.returncode for p in procs] == [0] * 4
    assert len(log.read_text().split()) == 1, log.read_text()
    assert len(set(outs)) == 1 and outs[0].endswith(" 200000"), outs
    assert sorted(p.name for p in tmp_path.iterdir()) == ["builds.log", "entry.npz", "entry.npz.lock",
                                                           "go"]
