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
