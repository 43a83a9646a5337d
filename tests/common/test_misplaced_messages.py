"""Messages accepted only where they belong (issue 12, finding 2): common.keys.misplaced is the one rule, and
TypedSubscriber applies it over real Zenoh; bad input is logged at most once per key per second."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from common import keys
from common import messages as m
from common.ratelog import RateLimitedLog
from common.transport import TypedPublisher, TypedSubscriber


def _chunk(rig: str = "r1", arm: str = "left") -> m.ActionChunk:
    return m.ActionChunk(rig=rig, arm=arm, joints=["a"], model="x", obs_t_ns=0, t0_ns=0,
                         ref=np.zeros((2, 3, 1)))


@pytest.mark.parametrize(
    ("key", "msg", "reason"),
    [
        (keys.episode("r1"), m.EpisodeEvent(rig="r1", event="stop", episode="e"), None),
        (keys.cmd("r1"), m.EpisodeEvent(rig="r1", event="stop", episode="e"), "wrong_schema"),
        (keys.camera("r1", "top"), m.EpisodeEvent(rig="r1", event="stop", episode="e"), "wrong_schema"),
        (keys.chunk("r1", "left"), m.EpisodeEvent(rig="r1", event="stop", episode="e"), "wrong_schema"),
        (keys.episode("r1"), m.EpisodeEvent(rig="r2", event="stop", episode="e"), "wrong_rig"),
        (keys.episode("r1"), m.Command(rig="r1", mode="hold"), "wrong_schema"),
        (keys.chunk("r1", "left"), m.Clock(rig="r1", tick=1), "wrong_schema"),
        (keys.camera("r1", "top"), m.Clock(rig="r1", tick=1), "wrong_schema"),
        (keys.chunk("r1", "left"), _chunk(), None),
        (keys.chunk("r1", "left"), _chunk(arm="right"), "wrong_arm"),
        (keys.chunk("r1", "left"), _chunk(rig="r2"), "wrong_rig"),
        (keys.camera("r1", "top"), m.CameraFrame(rig="r1", camera="wrist", encoding="jpeg", width=1, height=1,
                                                 data=b"x"), "wrong_camera"),
        (keys.status("r1", "recorder"), m.Status(service="policy", rig="r1", state="ok"), "wrong_service"),
        (keys.alive("r1", "recorder"), m.Clock(rig="r1", tick=1), "wrong_schema"),
        ("other/r1/cmd", m.Command(rig="r1", mode="hold"), "not_a_biact_key"),
    ],
)
def test_the_rule(key, msg, reason) -> None:  # noqa: ANN001
    assert keys.misplaced(key, msg) == reason


def test_a_subscriber_drops_and_counts_what_does_not_fit_its_key(zenoh_pair, wait_for, caplog) -> None:  # noqa: ANN001
    a, b = zenoh_pair
    caplog.set_level(logging.WARNING, logger="common.transport")
    typed = TypedSubscriber(b, keys.episode("r1"), m.EpisodeEvent)
    wild = TypedSubscriber(b, keys.rig_all("r1"))  # any schema, any key of the rig
    pubs = {k: TypedPublisher(a, k) for k in (keys.episode("r1"), keys.cmd("r1"), keys.chunk("r1", "left"))}
    assert wait_for(lambda: all(p.matching for p in pubs.values()))
    stop_here = m.EpisodeEvent(rig="r1", event="stop", episode="e")
    for _ in range(50):
        pubs[keys.episode("r1")].put(m.EpisodeEvent(rig="r2", event="stop", episode="e"))  # another rig's
        pubs[keys.cmd("r1")].put(stop_here)  # an event on the command key
        pubs[keys.chunk("r1", "left")].put(m.Clock(rig="r1", tick=3))  # a clock on a chunk key
    pubs[keys.episode("r1")].put(stop_here)
    assert wait_for(lambda: typed.counters["received"] == 51 and wild.counters["received"] == 151)
    got = typed.drain()
    assert [(msg.rig, k) for msg, k in got] == [("r1", keys.episode("r1"))]
    assert typed.counters["misplaced"] == 50 and typed.counters["misplaced.wrong_rig"] == 50
    wild_got = wild.drain()
    assert [(type(msg), k) for msg, k in wild_got] == [(m.EpisodeEvent, keys.episode("r1"))]
    assert wild.counters["misplaced"] == 150 and wild.counters["misplaced.wrong_schema"] == 100
    assert typed.counters["invalid"] == wild.counters["invalid"] == 0
    assert "wrong_rig" in typed.last_error
    # a few lines, not 200: one per key per second at most (this all happened within a second or two)
    lines = [r for r in caplog.records if "does not belong here" in r.getMessage()]
    assert 4 <= len(lines) <= 12, len(lines)


def test_rate_limited_log_counts_what_it_holds_back(caplog) -> None:  # noqa: ANN001
    t = [0.0]
    log = logging.getLogger("test.ratelog")
    caplog.set_level(logging.WARNING, logger="test.ratelog")
    rl = RateLimitedLog(log, 1.0, clock=lambda: t[0])
    for i in range(100):  # 100/s for 3 s on one key, 1/s on another
        t[0] = i * 0.03
        rl("biact/r1/cmd", f"bad {i}")
        if i % 33 == 0:
            rl("biact/r1/episode", "bad")
    text = [r.getMessage() for r in caplog.records]
    assert [x for x in text if x.startswith("biact/r1/cmd")] == [  # lines at t = 0, 1.02, 2.04
        "biact/r1/cmd: bad 0", "biact/r1/cmd: bad 34 (and 33 more in the last 1.0 s)",
        "biact/r1/cmd: bad 68 (and 33 more in the last 1.0 s)"]
    assert [x for x in text if x.startswith("biact/r1/episode")] == [  # t = 0, (0.99), 1.98, (2.97)
        "biact/r1/episode: bad", "biact/r1/episode: bad (and 1 more in the last 2.0 s)"]
    assert rl.held_back == 33 + 33 + 31 + 1 + 1 and rl.lines == 5
    rl.flush()
    assert [r.getMessage() for r in caplog.records[-2:]] == ["biact/r1/cmd: 31 more like the last one",
                                                             "biact/r1/episode: 1 more like the last one"]
