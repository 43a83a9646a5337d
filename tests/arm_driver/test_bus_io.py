"""Reading a rig's buses all at once (services.arm_driver.bus_io): two leader/follower pairs on four
DynamixelBuses through the real dynamixel-sdk, each on its own protocol emulator on a pty. Multiplexed reads
(one select over every port) and concurrent reads (a thread per port) give exactly what sequential reads give,
a fault on any one bus takes the driver's fault path (estop, torque off) for its pair only, a bus whose
overlapped reply is bad or that cannot overlap is read whole with its usual fallback, and sim rigs stay
sequential. States and counts only, never timings."""

from __future__ import annotations

import queue
from collections.abc import Iterator

import numpy as np
import pytest

from common import xm430
from common.errors import ConfigError
from common.motor_bus import BusFault
from services.arm_driver.bus_io import BusReader
from services.arm_driver.config import ArmConfig, RigConfig, parse_rig
from services.arm_driver.control import load_robot_config
from services.arm_driver.driver import ArmDriver
from services.arm_driver.hardware.dynamixel_bus import DynamixelBus
from services.arm_driver.rig import make_pair
from sim.dynamixel.emulator import DxlEmulator

IDS = [1, 2, 3, 4, 5]
ARMS = ("left", "right")


@pytest.fixture(params=["multiplexed", "concurrent"])
def four_buses(request: pytest.FixtureRequest) -> Iterator[tuple[ArmDriver, list[DxlEmulator]]]:
    """A two-pair OMX rig on four emulated buses (leader, follower of left, then of right), every pair in
    idle (torque on, zero current), and the driver's bus reader overlapped (each way in turn)."""
    robot = load_robot_config("omx")
    emus = [DxlEmulator(IDS, baud=4_000_000).start() for _ in range(4)]
    buses = [DynamixelBus(e.port, IDS, rx_timeout_ms=60.0, retries=3).connect() for e in emus]
    rig = RigConfig(name="hw", host="", robot="omx", backend="dynamixel", task="", operator="none",
                    arms=tuple(ArmConfig(a) for a in ARMS), bus_io=request.param)
    out: queue.SimpleQueue = queue.SimpleQueue()
    pairs = [make_pair(i, arm, rig, robot, buses[2 * i], buses[2 * i + 1], out) for i, arm in enumerate(ARMS)]
    driver = ArmDriver("hw", pairs, out, bus_io=rig.bus_io)
    for p in pairs:
        driver.set_mode(p, "idle", reason="test")
    yield driver, emus
    driver.torque_off()
    driver.close()
    for b in buses:
        b.close()
    for e in emus:
        e.stop()


def _pose(k: int) -> np.ndarray:
    """A distinct pose per bus (rad), so a read landing in the wrong pair's buffer cannot pass."""
    return np.array([0.1, -0.2, 0.3, -0.4, 0.5]) * (k + 1)


def _snapshot(driver: ArmDriver) -> list[np.ndarray]:
    return [a.copy() for p in driver.pairs for a in (p.lp, p.lv, p.lc, p.fp, p.fv, p.fc)]


def test_overlapped_reads_agree_with_sequential_reads(four_buses) -> None:  # noqa: ANN001
    driver, emus = four_buses
    assert driver.io.overlapped and driver.io.lanes == 4
    for p in driver.pairs:
        driver.set_mode(p, "estop", reason="torque off: the shafts stay where the hand puts them")
    for k, emu in enumerate(emus):
        for j, theta in zip(IDS, _pose(k), strict=True):
            emu.move_by_hand(j, float(theta))
    sequential = BusReader(driver.pairs, "sequential")
    for _ in range(3):
        assert driver.io.read() == []
        concurrent = _snapshot(driver)
        assert sequential.read() == []
        assert all(np.array_equal(a, b) for a, b in zip(concurrent, _snapshot(driver), strict=True))
    # and each pair's buffers hold its own buses' poses
    for i, p in enumerate(driver.pairs):
        assert np.allclose(p.lp, _pose(2 * i), atol=1.5 * xm430.RAD_PER_COUNT)
        assert np.allclose(p.fp, _pose(2 * i + 1), atol=1.5 * xm430.RAD_PER_COUNT)


def test_ticks_run_on_overlapped_reads(four_buses) -> None:  # noqa: ANN001
    driver, emus = four_buses
    for p in driver.pairs:
        driver.set_mode(p, "teleop", reason="test")
    for _ in range(50):
        driver.step(driver.now_ns + 1_000_000)
    assert all(not p.estopped and p.counters["bus_faults"] == 0 for p in driver.pairs)
    # every tick read each bus once (one fast sync read) and wrote it once
    assert all(b.stats["reads"] >= 50 and b.stats["writes"] >= 50
               for p in driver.pairs for b in (p.leader, p.follower))


@pytest.mark.parametrize("bus_index", [0, 3])
def test_a_fault_on_any_bus_estops_its_pair_with_torque_off(four_buses, bus_index: int) -> None:  # noqa: ANN001
    driver, emus = four_buses
    for p in driver.pairs:
        driver.set_mode(p, "teleop", reason="test")
    for _ in range(5):
        driver.step(driver.now_ns + 1_000_000)
    faulty, healthy = driver.pairs[bus_index // 2], driver.pairs[1 - bus_index // 2]
    emus[bus_index].silence(3)  # motor 3 of that bus stops answering (a cable pulled)
    for _ in range(3):
        driver.step(driver.now_ns + 1_000_000)
    assert faulty.estopped and faulty.counters["bus_faults"] >= 1
    assert any(f.startswith("bus:") for f in faulty.faults)
    for k in (2 * (bus_index // 2), 2 * (bus_index // 2) + 1):  # both buses of the faulty pair
        torque = emus[k].torque_enabled()
        answering = [i for i in IDS if not (k == bus_index and i == 3)]  # a silent motor cannot be told
        assert [torque[i] for i in answering] == [0] * len(answering)
    # the other pair runs on, torque on
    assert not healthy.estopped and healthy.law == "teleop"
    for k in (2 * (1 - bus_index // 2), 2 * (1 - bus_index // 2) + 1):
        assert set(emus[k].torque_enabled().values()) == {1}
    # and the loop keeps ticking: the faulty pair estopped, recorded as such
    for _ in range(10):
        driver.step(driver.now_ns + 1_000_000)
    assert faulty.estopped and not healthy.estopped


class _BrokenBus:
    """A MotorBus whose read has a bug (not a BusFault): the loop thread must see it."""

    port_name = "/dev/broken"
    n_motors = 5

    def read(self, pos: np.ndarray, vel: np.ndarray, cur: np.ndarray) -> None:
        raise ZeroDivisionError("bug in a bus backend")


def test_an_error_in_a_worker_lane_is_raised_on_the_loop_thread(four_buses) -> None:  # noqa: ANN001
    driver, _ = four_buses
    right = driver.pairs[1]
    healthy = right.follower
    right.follower = _BrokenBus()
    reader = BusReader(driver.pairs, "concurrent")
    try:
        assert reader.lanes == 4
        with pytest.raises(ZeroDivisionError):
            reader.read()
        right.follower = healthy
    finally:
        reader.close()


def test_bus_fault_from_a_lane_is_reported_for_its_pair(four_buses) -> None:  # noqa: ANN001
    driver, emus = four_buses
    emus[2].silence(1)  # the right pair's leader bus
    faults = driver.io.read()
    assert [i for i, _ in faults] == [1] and isinstance(faults[0][1], BusFault)


def test_a_bad_overlapped_reply_or_a_bus_that_cannot_overlap_is_read_whole(four_buses) -> None:  # noqa: ANN001
    """Multiplexed: a garbled reply on one bus falls back within the same read (read()'s plain sync read),
    a bus on the SDK path reads whole beside the overlapped ones, and every pair still gets its own values."""
    driver, emus = four_buses
    if not driver.io.mode.startswith("multiplexed"):
        pytest.skip("the multiplexed reader's fallbacks")
    for p in driver.pairs:
        driver.set_mode(p, "estop", reason="torque off: the shafts stay where the hand puts them")
    for k, emu in enumerate(emus):
        for j, theta in zip(IDS, _pose(k), strict=True):
            emu.move_by_hand(j, float(theta))
    buses = [b for p in driver.pairs for b in (p.leader, p.follower)]
    emus[1].corrupt_next(2, 1)  # the left follower's next status packet fails its CRC
    buses[2].lean_path = False  # the right leader reads through the SDK: it cannot overlap
    fast_failures = buses[1].stats["fast_failures"]
    assert driver.io.read() == []
    assert buses[1].stats["fast_failures"] == fast_failures + 1
    for i, p in enumerate(driver.pairs):
        assert np.allclose(p.lp, _pose(2 * i), atol=1.5 * xm430.RAD_PER_COUNT)
        assert np.allclose(p.fp, _pose(2 * i + 1), atol=1.5 * xm430.RAD_PER_COUNT)


def test_a_bus_whose_port_is_gone_faults_its_pair_and_the_other_pair_reads_on(four_buses) -> None:  # noqa: ANN001
    driver, emus = four_buses
    emus[3].stop()  # the right follower's adapter is unplugged: its pty is closed
    faults = driver.io.read()
    assert [i for i, _ in faults] == [1] and isinstance(faults[0][1], BusFault)
    assert "serial I/O failed" in str(faults[0][1]) or "not answering" in str(faults[0][1])
    assert driver.io.read() != [] and not any(i == 0 for i, _ in driver.io.read())


def test_hardware_rigs_read_concurrently_by_default(four_buses) -> None:  # noqa: ANN001
    driver, _ = four_buses
    auto = BusReader(driver.pairs, "auto")
    try:
        assert auto.mode == "concurrent (4 lanes)"
        assert auto.read() == []
    finally:
        auto.close()


def test_sim_rigs_read_in_sequence_and_bad_bus_io_is_named() -> None:
    from services.arm_driver.rig import bare_sim_rig

    rig = bare_sim_rig(load_robot_config("omx"), pairs=("left", "right"))
    try:
        assert rig.driver.io.mode == "sequential"
    finally:
        rig.close()
    raw = {"rigs": {"r": {"bus_io": "parallel", "arms": {"a": {}}}}}
    with pytest.raises(ConfigError, match="bus_io") as info:
        parse_rig(raw, "r", "deploy.toml")
    assert "sequential" in str(info.value) and "deploy.toml" in str(info.value)
