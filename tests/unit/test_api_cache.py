"""The API's bounded caches forget the entry used longest ago."""
import pytest

from api.cache import BoundedCache


def test_the_entry_used_longest_ago_goes_first():
    cache: BoundedCache[str, int] = BoundedCache(2)
    cache.put("a", 1)
    cache.put("b", 2)
    assert cache.get("a") == 1  # a is now the newer
    cache.put("c", 3)
    assert (cache.get("a"), cache.get("b"), cache.get("c")) == (1, None, 3) and len(cache) == 2
    cache.put("a", 4)  # replacing keeps the size
    assert cache.get("a") == 4 and len(cache) == 2
    cache.pop("a")
    cache.pop("missing")
    assert cache.get("a") is None and len(cache) == 1


def test_a_cache_holds_at_least_one_entry():
    with pytest.raises(ValueError, match="at least one entry"):
        BoundedCache(0)
