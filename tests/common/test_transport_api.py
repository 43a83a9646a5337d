"""common.transport over real loopback sessions: config assembly, typed pub/sub counters, queue policy,
status queries and liveliness."""

from __future__ import annotations

import json
import threading

import pytest

from common import keys
from common.errors import BiactError
from common.messages import Clock, Command, Status
from common.transport import (
    TransportConfig,
    TypedPublisher,
    TypedSubscriber,
    alive_now,
    declare_status,
    declare_token,
    open_session,
    query_status,
    watch_liveliness,
)


def test_config_passes_tls_acl_and_extra_keys_into_zenoh():
    acl = {"enabled": True, "default_permission": "deny", "rules": [], "subjects": [], "policies": []}
    cfg = TransportConfig(mode="client", connect=["tcp/10.0.0.1:7447"], tls={"enable_mtls": True}, acl=acl,
                          extra={"scouting/gossip/enabled": False, "queries_default_timeout": 1234})
    z = cfg.to_zenoh()
    assert json.loads(z.get_json("mode")) == "client"
    assert json.loads(z.get_json("connect/endpoints")) == ["tcp/10.0.0.1:7447"]
    assert json.loads(z.get_json("scouting/multicast/enabled")) is False
    assert json.loads(z.get_json("transport/link/tls"))["enable_mtls"] is True
    got_acl = json.loads(z.get_json("access_control"))
    assert got_acl["enabled"] is True and got_acl["default_permission"] == "deny"
    assert json.loads(z.get_json("scouting/gossip/enabled")) is False
    assert json.loads(z.get_json("queries_default_timeout")) == 1234


def test_config_rejects_bad_values_with_the_field_name():
    with pytest.raises(ValueError, match="mode"):
        TransportConfig(mode="mesh")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="connect"):
        TransportConfig(connect="tcp/1.2.3.4:7447")  # type: ignore[arg-type]
    with pytest.raises(BiactError, match="no/such/key"):
        TransportConfig(extra={"no/such/key": 1}).to_zenoh()
    assert TransportConfig.loopback(7000, True).listen == ["tcp/127.0.0.1:7000"]
    assert TransportConfig.loopback(7000, False).connect == ["tcp/127.0.0.1:7000"]


def test_open_session_reports_an_unusable_endpoint(free_port):
    with pytest.raises(BiactError, match="listen"):
        open_session(TransportConfig(listen=["tcp/203.0.113.77:1"]))  # not an address of this host


def test_publisher_numbers_messages_and_subscriber_counts(zenoh_pair, wait_for):
    a, b = zenoh_pair
    key = keys.cmd("r1")
    sub = TypedSubscriber(b, key, Command)
    assert sub.age_s() == float("inf") and sub.rate_hz == 0.0
    pub = TypedPublisher(a, key)
    assert wait_for(lambda: pub.matching)
    for mode in ("idle", "teleop", "hold"):
        pub.put(Command(rig="r1", mode=mode))
    pub.put_bytes(b"\x93\x01\x02\x03")
    assert wait_for(lambda: sub.counters["received"] == 4)
    items = sub.drain()
    assert [msg.seq for msg, _ in items] == [0, 1, 2] and pub.seq == 3
    assert sub.age_s() < 60.0 and sub.rate_hz > 0.0
    assert [msg.mode for msg, _ in items] == ["idle", "teleop", "hold"]
    assert sub.counters["invalid"] == 1 and "not msgpack" not in (sub.last_error or "x")
    assert pub.counters["sent"] == 4


def test_wrong_schema_on_a_typed_key_is_counted_invalid(zenoh_pair, wait_for):
    a, b = zenoh_pair
    sub = TypedSubscriber(b, keys.cmd("r1"), Command)
    pub = TypedPublisher(a, keys.cmd("r1"))
    assert wait_for(lambda: pub.matching)
    pub.put(Clock(rig="r1", tick=1))
    pub.put(Command(rig="r1", mode="idle"))
    got = sub.recv(5.0)
    assert got is not None and got[0].mode == "idle"
    assert sub.counters["invalid"] == 1 and "schema" in sub.last_error


def test_callback_exceptions_are_counted_and_delivery_continues(zenoh_pair, wait_for):
    a, b = zenoh_pair
    seen: list[int] = []
    done = threading.Event()

    def on_message(msg: Clock, key: str) -> None:
        seen.append(msg.tick)
        if msg.tick % 2:
            raise RuntimeError("consumer bug")
        if msg.tick == 4:
            done.set()

    sub = TypedSubscriber(b, keys.clock("r1"), Clock, on_message=on_message)
    pub = TypedPublisher(a, keys.clock("r1"))
    assert wait_for(lambda: pub.matching)
    for tick in range(5):
        pub.put(Clock(rig="r1", tick=tick))
    assert done.wait(5.0)
    assert seen == [0, 1, 2, 3, 4]
    assert sub.counters["callback_errors"] == 2 and "consumer bug" in sub.last_error
    assert sub.recv(0.0) is None  # with a callback nothing is queued


def test_full_queue_drops_the_oldest_and_latest_keeps_the_newest(zenoh_pair, wait_for):
    a, b = zenoh_pair
    sub = TypedSubscriber(b, keys.clock("r1"), Clock, queue_size=3)
    pub = TypedPublisher(a, keys.clock("r1"))
    assert wait_for(lambda: pub.matching)
    for tick in range(6):
        pub.put(Clock(rig="r1", tick=tick))
    assert wait_for(lambda: sub.counters["received"] == 6)
    assert sub.counters["dropped"] == 3
    assert [msg.tick for msg, _ in sub.drain()] == [3, 4, 5]
    pub.put(Clock(rig="r1", tick=6))
    pub.put(Clock(rig="r1", tick=7))
    assert wait_for(lambda: sub.counters["received"] == 8)
    newest = sub.latest()
    assert newest is not None and newest[0].tick == 7 and sub.counters["dropped"] == 4
    assert sub.latest() is None


def test_status_queryable_answers_and_survives_a_failing_status_function(zenoh_pair, wait_for):
    a, b = zenoh_pair
    calls = {"n": 0}

    def status() -> Status:
        calls["n"] += 1
        if calls["n"] == 2:
            raise RuntimeError("boom")
        return Status(service="drv", rig="r1", state="running", counters={"invalid": 3}, stats={"hz": 999.5})

    server = declare_status(a, keys.status("r1", "drv"), status)
    first = wait_for(lambda: query_status(b, "biact/r1/status/*", timeout=1.0))  # declaration propagates
    assert len(first) == 1 and first[0].counters == {"invalid": 3} and first[0].state == "running"
    assert query_status(b, keys.status("r1", "drv")) == []  # the error reply is skipped, not raised
    third = query_status(b, keys.status("r1", "drv"))
    assert len(third) == 1 and third[0].seq == 1
    assert server.counters == {"queries": 3, "errors": 1}


def test_liveliness_reports_appear_and_disappear(zenoh_pair, zenoh_cfg_factory, wait_for):
    a, b = zenoh_pair
    changes: list[tuple[str, bool]] = []
    early = declare_token(a, keys.alive("r1", "early"))
    watcher = watch_liveliness(b, "biact/r1/alive/*", lambda k, alive: changes.append((k, alive)))
    assert wait_for(lambda: ("biact/r1/alive/early", True) in changes)  # history: already-alive tokens
    c = open_session(zenoh_cfg_factory(listen=False))
    try:
        late = declare_token(c, keys.alive("r1", "late"))  # keep a reference: a dropped token is undeclared
        assert wait_for(lambda: ("biact/r1/alive/late", True) in changes)
        both = ["biact/r1/alive/early", "biact/r1/alive/late"]
        assert wait_for(lambda: sorted(alive_now(b, "biact/r1/alive/*")) == both)
    finally:
        c.close()  # a process going away: its token disappears at once
    assert wait_for(lambda: ("biact/r1/alive/late", False) in changes)
    del late
    early.undeclare()
    assert wait_for(lambda: ("biact/r1/alive/early", False) in changes)
    watcher.undeclare()


def test_subscriber_reports_the_sample_key_for_wildcards_and_its_own_key_otherwise(zenoh_pair, wait_for):
    # A wildcard-free subscription passes its own key string instead of building one per sample; a wildcard
    # one must still name the key each sample arrived on.
    a, b = zenoh_pair
    fixed = TypedSubscriber(b, keys.clock("r1"), Clock)
    wild = TypedSubscriber(b, keys.rig_all("r1"))
    pubs = [TypedPublisher(a, keys.clock("r1")), TypedPublisher(a, keys.cmd("r1"))]
    assert wait_for(lambda: all(p.matching for p in pubs))
    pubs[0].put(Clock(rig="r1", tick=1))
    pubs[1].put(Command(rig="r1", mode="hold"))
    assert wait_for(lambda: wild.counters["received"] == 2 and fixed.counters["received"] == 1)
    assert [k for _, k in fixed.drain()] == [keys.clock("r1")]
    assert sorted(k for _, k in wild.drain()) == sorted([keys.clock("r1"), keys.cmd("r1")])
