"""What keeps the center's replies cheap: the reply cache (valid for one store generation,
bounded in bytes). The timing windows behind ``stats`` are the runtime's (tests/test_node.py)."""

from __future__ import annotations

from services.center.cache import Encoded, ReplyCache
from services.center.service import JSON


def replies(n: int, tag: str = "x") -> list[Encoded]:
    return [("sar/center/victims", tag.encode() * n, JSON)]


def test_a_reply_is_reused_only_within_its_generation() -> None:
    c = ReplyCache(1000)
    c.put("victims", 3, replies(10))
    assert c.get("victims", 3) == replies(10)
    assert c.get("map", 3) is None
    assert c.get("victims", 4) is None, "a commit since: computed again"
    assert c.get("victims", 3) is None, "and the older entries are gone"


def test_a_reply_computed_before_a_newer_commit_is_not_kept() -> None:
    c = ReplyCache(1000)
    assert c.get("victims", 5) is None  # another worker already saw generation 5
    c.put("victims", 4, replies(10))  # computed while the store was at 4
    assert c.get("victims", 5) is None and c.get("victims", 4) is None


def test_the_oldest_replies_go_first_when_the_budget_is_reached() -> None:
    c = ReplyCache(100)
    for name in ("a", "b", "c"):
        c.put(name, 1, replies(40, name))
    assert c.get("a", 1) is None, "120 bytes do not fit in 100: the oldest went"
    assert c.get("b", 1) == replies(40, "b") and c.get("c", 1) == replies(40, "c")
    c.put("b", 1, replies(10, "B"))  # replacing an entry frees its old size
    c.put("d", 1, replies(50, "d"))
    assert [c.get(k, 1) is not None for k in "bcd"] == [True, True, True]
    c.put("huge", 1, replies(101))
    assert c.get("huge", 1) is None and c.get("b", 1) is not None, "too big alone: not kept"
