"""The policy server's logic: per-rig observation assembly, when to infer, batching across rigs, publishing.

Numbered steps of one pass of `PolicyServer.step()` (the loop thread; Zenoh callbacks only store data):
 1. for each rig, ask the chunk schedule (common.chunk_schedule, the rule the lockstep world and the
    evaluator apply too) whether a chunk is due on the rig's own clock (the newest state sample time); a rig
    whose clock has stopped for `stall_ms` with its newest observation unanswered is due as well (a lockstep
    world waiting for a chunk the rule did not foresee); never twice for one observation time, and at most
    `max_rate_hz`;
 2. assemble the latest observation of each due rig (policy_server.window.assemble, shared with the
    in-process evaluator): the newest frame per camera, and the follower state at the newest frame's time;
 3. check it against the checkpoint (arms, joints, cameras, aspect, finite values); a rejection is counted and
    its reason shown in status, and the observation never reaches the model;
 4. one forward for all due rigs (a batch when requests coincide);
 5. publish one ActionChunk per arm, stamped obs_t_ns = the observation time and t0_ns = obs_t_ns + dt, the
    time row 0 was trained to apply at (samples.py). Latency is not folded into the stamp: the arm driver
    knows its own clock and skips rows whose time has passed, so a late chunk is still correct, just shorter.

A recurrent checkpoint (the `lstm` variant) keeps one hidden state per rig in the runner, stepped once per
answered observation; the server also listens to each rig's episode events and commands, and starts that
rig's state from zeros at an episode start, when the rig enters a chunk mode, or when its clock goes back or
jumps (policy_server.recurrent, the rule the in-process evaluator applies too).
"""

from __future__ import annotations

import contextlib
import logging
import os
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from common import keys
from common.chunk_schedule import ChunkSchedule, PlannedChunk
from common.messages import ActionChunk, CameraFrame, Command, EpisodeEvent, JointStateBlock, Status
from common.transport import TypedPublisher, TypedSubscriber, declare_status, declare_token
from policy_server.observation import ASPECT_TOLERANCE, Observation
from policy_server.recurrent import EpisodeBoundaries
from policy_server.runner import PolicyChunk, PolicyRunner
from policy_server.window import ObservationWindow, Snapshot, assemble

log = logging.getLogger("policy_server")

SERVICE = "policy"


_REDUCED = {2: "IMREAD_REDUCED_COLOR_2", 4: "IMREAD_REDUCED_COLOR_4", 8: "IMREAD_REDUCED_COLOR_8"}


def decode_image(frame: CameraFrame, target_hw: tuple[int, int] | None = None) -> np.ndarray:
    """CameraFrame -> uint8 RGB [H, W, 3]. Raises ValueError if the bytes do not decode to the header's size.

    With target_hw, a JPEG is decoded at 1/2, 1/4 or 1/8 scale (libjpeg scales in the DCT domain, several
    times cheaper than a full decode) when that still leaves at least the model's size: a 640x360 frame for a
    112x64 model decodes straight to 160x90. A frame of the model's aspect ratio is then resized to exactly
    target_hw here, on the decoder thread, as the dataset does for training (area interpolation), so the
    inference path only stacks the images; a frame of another aspect is returned unresized, for the
    observation check to reject with its real size."""
    import cv2

    if frame.encoding == "raw_rgb8":
        rgb = np.frombuffer(frame.data, dtype=np.uint8).reshape(frame.height, frame.width, 3)
        return _fit(rgb, target_hw, cv2) if target_hw is not None else rgb

    factor = 1
    if target_hw is not None and frame.encoding == "jpeg":
        for f in (8, 4, 2):
            if frame.height // f >= target_hw[0] and frame.width // f >= target_hw[1]:
                factor = f
                break
    flag = getattr(cv2, _REDUCED[factor]) if factor > 1 else cv2.IMREAD_COLOR
    bgr = cv2.imdecode(np.frombuffer(frame.data, dtype=np.uint8), flag)
    if bgr is None:
        raise ValueError(f"{frame.encoding} data does not decode")
    want = (-(-frame.height // factor), -(-frame.width // factor))  # libjpeg rounds scaled sizes up
    if bgr.shape[:2] != want:
        raise ValueError(
            f"decoded {bgr.shape[1] * factor}x{bgr.shape[0] * factor}, header says "
            f"{frame.width}x{frame.height}"
        )
    if target_hw is not None:
        bgr = _fit(bgr, target_hw, cv2)  # resize before the colour conversion: fewer pixels to convert
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def _fit(img: np.ndarray, target_hw: tuple[int, int], cv2: Any) -> np.ndarray:
    """img resized to target_hw (area interpolation) when its aspect ratio is the model's; else unchanged."""
    h, w = target_hw
    if img.shape[:2] == (h, w):
        return img
    want = w / h
    if abs(img.shape[1] / img.shape[0] - want) / want > ASPECT_TOLERANCE:
        return img
    return cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)


@dataclass
class RigState:
    """What the server knows about one rig. Written by Zenoh callbacks under `lock`, read by the loop."""

    rig: str
    window: ObservationWindow
    schedule: ChunkSchedule = field(default_factory=ChunkSchedule)
    lockstep: bool = False  # the rig's world waits for chunks: answer the instant it paused at (window.py)
    lock: threading.Lock = field(default_factory=threading.Lock)
    decoded: dict[str, tuple[int, np.ndarray | None]] = field(default_factory=dict)  # camera -> (t_ns, rgb)
    counters: dict[str, int] = field(
        default_factory=lambda: {
            "states": 0,
            "frames": 0,
            "obs_rejected": 0,
            "inferences": 0,
            "chunks": 0,
            "not_ready": 0,
            "infer_errors": 0,
            "chunks_nonfinite": 0,
        }
    )
    last_reject: str = ""
    last_planned: PlannedChunk | None = None  # the newest chunk sent (what the schedule needs of it)
    last_obs_t: int = -1
    last_infer_wall: float = 0.0
    arrival_wall: float = 0.0  # perf_counter() when the newest state block arrived
    waiting: str = ""  # why the last due inference could not run (cleared when one runs)
    infer_ms: deque = field(default_factory=lambda: deque(maxlen=200))  # predict incl. preprocessing
    model_ms: deque = field(default_factory=lambda: deque(maxlen=200))  # the network's forward alone
    e2e_ms: deque = field(default_factory=lambda: deque(maxlen=200))  # state arrival -> chunk published
    wait_ms: deque = field(default_factory=lambda: deque(maxlen=200))  # state arrival -> forward starts
    # this host's wall clock at a state block's arrival minus its newest sample's time: the transport's delay
    # where the rig stamps with the same clock (one host, as bench e2e runs), else that plus the clock offset
    arrival_age_ms: deque = field(default_factory=lambda: deque(maxlen=200))
    boundaries: EpisodeBoundaries | None = None  # recurrent checkpoints: when the rig's state starts afresh

    def reject(self, reason: str) -> None:
        self.counters["obs_rejected"] += 1
        if reason != self.last_reject:
            log.warning("rig %s: observation rejected: %s", self.rig, reason)
        self.last_reject = reason

    def now_ns(self) -> int | None:
        """The rig's clock as seen here: the newest follower sample time over its arms."""
        return self.window.now_ns()


class PolicyServer:
    """Serves one checkpoint to several rigs over one Zenoh session. See the module docstring."""

    def __init__(
        self,
        runner: PolicyRunner,
        session: Any,
        rigs: list[str],
        *,
        schedule: ChunkSchedule | None = None,
        lockstep: tuple[str, ...] | list[str] = (),
        max_rate_hz: float = 0.0,
        max_frame_age_ms: float = 250.0,
        stall_ms: float = 20.0,
        decoders: int | None = None,
    ) -> None:
        """decoders: frame decoder threads (None: one per camera stream, up to the core count; 0: frames are
        decoded on the loop thread when an observation is assembled)."""
        self.runner, self.cfg, self.session = runner, runner.cfg, session
        rec = getattr(runner, "meta", {}).get("execution")  # default: the checkpoint's recommended schedule
        self.schedule = schedule or (ChunkSchedule(rec["replan_s"], rec["threshold"]) if rec
                                     else ChunkSchedule())
        self.max_rate_hz = max_rate_hz
        self.max_frame_age_ns = int(max_frame_age_ms * 1e6)
        self.stall_s = stall_ms / 1e3
        self.rigs = {
            r: RigState(r, ObservationWindow(self.cfg.arms, self.cfg.cameras), self.schedule, r in lockstep)
            for r in rigs
        }
        self._wake = threading.Event()
        # How this process is set up to serve (threads, wake-up latency, priority), stated in the status so a
        # figure can be read with the settings that produced it; serve() adds what it decided.
        self.settings: dict[str, float] = {}
        self._entities: list[Any] = []
        self._pubs: dict[tuple[str, str], TypedPublisher] = {}
        self.state = "warming"
        # Frames are decoded on their own thread as they arrive, so a JPEG decode is neither on Zenoh's
        # callback thread (it would delay state blocks) nor, usually, on the inference path. Set up before
        # any subscriber is declared: callbacks may fire at once, and one that fails drops its sample.
        self._decode_cond = threading.Condition()
        self._decode_pending: dict[tuple[str, str], None] = {}  # ordered set of (rig, camera)
        self._closing = False
        for r, rs in self.rigs.items():
            for arm in self.cfg.arms:
                self._entities.append(
                    TypedSubscriber(
                        session, keys.state(r, arm), JointStateBlock, on_message=self._state_cb(rs, arm)
                    )
                )
                self._pubs[(r, arm)] = TypedPublisher(session, keys.chunk(r, arm), express=True)
            for cam in self.cfg.cameras:
                self._entities.append(
                    TypedSubscriber(
                        session, keys.camera(r, cam), CameraFrame, on_message=self._frame_cb(rs, cam)
                    )
                )
            self._entities.append(declare_status(session, keys.status(r, SERVICE), self._status_fn(rs)))
        if runner.recurrent:
            for r, rs in self.rigs.items():
                rs.boundaries = EpisodeBoundaries(self.cfg.dt_ns)
                b = rs.boundaries
                self._entities.append(TypedSubscriber(session, keys.episode(r), EpisodeEvent,
                                                      on_message=lambda m, k, b=b: b.note_event(m)))
                self._entities.append(TypedSubscriber(session, keys.cmd(r), Command,
                                                      on_message=lambda m, k, b=b: b.note_command(m)))
        self._subs = [e for e in self._entities if isinstance(e, TypedSubscriber)]
        self._tokens: list[Any] = []
        # One decoder per camera stream, up to the core count: the cameras of one observation arrive
        # together, and OpenCV decodes without the GIL, so they decode side by side instead of in a queue
        # and the forward starts sooner (docs/choices.md). bench e2e --compare measures the alternatives.
        n_dec = (max(1, min(len(self.rigs) * len(self.cfg.cameras), os.cpu_count() or 1)) if decoders is None
                 else max(0, decoders))
        self._decoders = [
            threading.Thread(target=self._decode_loop, name=f"policy-frame-decoder-{i}", daemon=True)
            for i in range(n_dec)
        ]
        for t in self._decoders:
            t.start()
        self.settings["decoder_threads"] = float(n_dec)

    # --- Zenoh callbacks: check cheaply and store; never infer or publish here ---
    def _state_cb(self, rs: RigState, arm: str):
        want = self.cfg.joints_of(arm)

        def cb(msg: JointStateBlock, key: str) -> None:
            rs.counters["states"] += 1
            if list(msg.joints) != want:
                rs.reject(
                    f"arm {arm!r}: state joints {list(msg.joints)} do not match the checkpoint's {want}"
                )
                return
            f = msg.follower
            if not (np.isfinite(f.pos).all() and np.isfinite(f.vel).all() and np.isfinite(f.tau).all()):
                rs.reject(f"arm {arm!r}: non-finite follower state")
                return
            with rs.lock:
                rs.window.add_block(arm, msg)
                rs.arrival_wall = time.perf_counter()
            self._wake.set()
            rs.arrival_age_ms.append((time.time_ns() - msg.t_ns - (msg.n - 1) * msg.dt_ns) / 1e6)

        return cb

    def _frame_cb(self, rs: RigState, cam: str):
        def cb(msg: CameraFrame, key: str) -> None:
            rs.counters["frames"] += 1
            with rs.lock:
                rs.window.add_frame(cam, msg)
            if self._decoders:  # else decoded on the loop thread, when an observation needs it
                with self._decode_cond:
                    self._decode_pending[(rs.rig, cam)] = None
                    self._decode_cond.notify_all()
            if rs.lockstep:
                self._wake.set()  # a paused world's frame may be what a due observation waits for

        return cb

    def _status_fn(self, rs: RigState):
        def fn() -> Status:
            c = dict(rs.counters)
            if rs.boundaries is not None:
                c.update(rs.boundaries.counters)
            for sub in self._subs:
                if f"/{rs.rig}/" in sub.key:
                    c["invalid"] = c.get("invalid", 0) + sub.counters["invalid"]
                    c["misplaced"] = c.get("misplaced", 0) + sub.counters["misplaced"]
            stats: dict[str, float] = {
                "threshold": rs.schedule.threshold, "replan_s": rs.schedule.replan_s,
                "lockstep": float(rs.lockstep), "chunk_size": float(self.cfg.chunk_size),
            }
            stats[f"engine:{self.runner.engine_mode}"] = 1.0  # which inference engine runs (inference.py)
            stats.update({f"setting:{k}": v for k, v in self.settings.items()})
            if rs.infer_ms:
                stats["infer_ms_last"] = float(rs.infer_ms[-1])
                stats["infer_ms_median"] = float(np.median(rs.infer_ms))
            if rs.model_ms:
                stats["model_ms_median"] = float(np.median(rs.model_ms))
            if rs.e2e_ms:
                stats["state_to_chunk_ms_median"] = float(np.median(rs.e2e_ms))
            if rs.wait_ms:
                stats["state_to_forward_ms_median"] = float(np.median(rs.wait_ms))
            if rs.arrival_age_ms:
                stats["state_age_on_arrival_ms_median"] = float(np.median(rs.arrival_age_ms))
            now = rs.now_ns()
            last = rs.last_planned
            if last is not None and now is not None:
                stats["rows_left"] = float(rs.schedule.rows_left(now, last.t0_ns, last.k, last.dt_ns))
            faults = [f"obs_rejected: {rs.last_reject}"] if rs.last_reject else []
            if rs.waiting:
                faults.append(f"waiting: {rs.waiting}")
            return Status(
                t_ns=now or 0,
                service=SERVICE,
                rig=rs.rig,
                state=self.state,
                counters=c,
                stats=stats,
                faults=faults,
            )

        return fn

    # --- lifecycle ---
    def start(self) -> None:
        """Declare presence (the runner has already warmed up)."""
        for r in self.rigs:
            self._tokens.append(declare_token(self.session, keys.alive(r, SERVICE)))
        self.state = "ready"
        log.info(
            "serving %s to rigs %s (model %s, %s)",
            self.cfg.variant,
            list(self.rigs),
            self.runner.model_id,
            self.runner.describe(),
        )

    def _decode_loop(self) -> None:
        while True:
            with self._decode_cond:
                self._decode_cond.wait_for(lambda: self._decode_pending or self._closing)
                if self._closing:
                    return
                rig, cam = next(iter(self._decode_pending))
                del self._decode_pending[(rig, cam)]
            rs = self.rigs[rig]
            with rs.lock:
                f = rs.window.frames.get(cam)
            if f is not None:
                self._decode_into(rs, cam, f)

    def _decode_into(self, rs: RigState, cam: str, f: CameraFrame) -> np.ndarray | None:
        """The decoded image of frame f (None if it does not decode: rejected and counted once)."""
        cached = rs.decoded.get(cam)
        if cached is not None and cached[0] == f.t_ns:
            return cached[1]
        img: np.ndarray | None
        try:
            img = decode_image(f, self.cfg.image_size)
        except ValueError as exc:
            rs.reject(f"camera {cam!r}: {exc}")
            img = None
        with self._decode_cond:
            done = rs.decoded.get(cam)
            if done is None or done[0] <= f.t_ns:  # two decoders may finish one camera out of order
                rs.decoded[cam] = (f.t_ns, img)
            self._decode_cond.notify_all()
        return img

    def close(self) -> None:
        with self._decode_cond:
            self._closing = True
            self._decode_cond.notify_all()
        for t in self._decoders:
            t.join(timeout=2.0)
        for t in self._tokens:
            with contextlib.suppress(Exception):  # already closed with the session
                t.undeclare()
        for e in self._entities:
            e.undeclare()
        for p in self._pubs.values():
            p.undeclare()

    def run(self, stop: threading.Event) -> None:
        while not stop.is_set():
            self._wake.wait(min(0.05, self.stall_s / 2) if self.stall_s > 0 else 0.05)
            self._wake.clear()
            self.step()

    # --- steps 1-5 ---
    def _due(self, rs: RigState) -> bool:
        now = rs.now_ns()
        if now is None:
            return False
        if self.max_rate_hz > 0 and time.perf_counter() - rs.last_infer_wall < 1.0 / self.max_rate_hz:
            return False
        # At most once per stall: assembly refuses an observation already answered.
        stalled = self.stall_s > 0 and time.perf_counter() - rs.arrival_wall > self.stall_s
        return rs.schedule.due(now, rs.last_planned, stalled=stalled)

    def _decoded(self, rs: RigState, cam: str, f: CameraFrame) -> np.ndarray | None:
        """The image of frame f: from the decoder thread (normally done or nearly done with it) or here."""
        if not self._decoders:
            return self._decode_into(rs, cam, f)
        with self._decode_cond:
            ready = self._decode_cond.wait_for(
                lambda: rs.decoded.get(cam, (None, None))[0] == f.t_ns, timeout=0.02
            )
            cached = rs.decoded.get(cam)
        return cached[1] if ready and cached is not None else self._decode_into(rs, cam, f)

    def _assemble(self, rs: RigState) -> Observation | None:
        with rs.lock:
            snap = Snapshot.of(rs.window)
        obs, why = assemble(snap, lambda cam, f: self._decoded(rs, cam, f), after_t_ns=rs.last_obs_t,
                            max_frame_age_ns=self.max_frame_age_ns, fresh_frames=rs.lockstep)
        if obs is None and why:
            rs.counters["not_ready"] += 1
            rs.waiting = why
        return obs

    def step(self) -> int:
        """One pass over the rigs; returns the number of chunks published."""
        due: list[tuple[RigState, Observation, float]] = []
        for rs in self.rigs.values():
            if not self._due(rs):
                continue
            arrival = rs.arrival_wall
            obs = self._assemble(rs)
            if obs is None:
                continue
            reason = self.runner.check(obs)
            if reason is not None:
                rs.reject(reason)
                rs.last_obs_t = obs.t_ns
                continue
            due.append((rs, obs, arrival))
        if not due:
            return 0
        for rs, obs, _ in due:
            if rs.boundaries is not None:
                why = rs.boundaries.before_step(obs.t_ns)
                if why is not None:
                    self.runner.reset(rs.rig)
                    log.info("rig %s: recurrent state starts afresh (%s)", rs.rig, why)
        t = time.perf_counter()
        try:
            chunks = self.runner.predict_batch([o for _, o, _ in due], checked=True,
                                               streams=[rs.rig for rs, _, _ in due])
        except Exception as exc:  # noqa: BLE001 - a failing forward is counted and reported, never fatal
            log.exception("inference failed")
            for rs, obs, _ in due:
                rs.counters["infer_errors"] += 1
                rs.waiting = f"inference failed: {type(exc).__name__}: {exc}"
                rs.last_obs_t = obs.t_ns
            return 0
        infer_ms = (time.perf_counter() - t) * 1e3
        n = 0
        for (rs, obs, arrival), ch in zip(due, chunks, strict=True):
            published = self._publish(rs, ch)
            n += published
            rs.counters["inferences"] += 1
            rs.infer_ms.append(infer_ms)
            rs.model_ms.append(ch.infer_s * 1e3)
            rs.e2e_ms.append((time.perf_counter() - arrival) * 1e3)
            rs.wait_ms.append((t - arrival) * 1e3)
            rs.last_obs_t, rs.last_infer_wall = obs.t_ns, t
            if published:
                rs.last_planned = PlannedChunk(ch.obs_t_ns, ch.t0_ns, self.cfg.chunk_size, ch.dt_ns)
                rs.waiting = ""
        self.state = "serving"
        return n

    def _publish(self, rs: RigState, ch: PolicyChunk) -> int:
        now = rs.now_ns() or ch.obs_t_ns
        if not all(np.isfinite(r).all() for r in ch.ref.values()):
            # the codec would refuse it anyway; no arm ever sees a NaN reference, and none of the arms gets a
            # chunk the others lack
            rs.counters["chunks_nonfinite"] += 1
            rs.waiting = "the model produced non-finite references"
            return 0
        for arm in self.cfg.arms:
            self._pubs[(rs.rig, arm)].put(
                ActionChunk(
                    t_ns=now,
                    rig=rs.rig,
                    arm=arm,
                    joints=ch.joints[arm],
                    model=ch.model,
                    obs_t_ns=ch.obs_t_ns,
                    t0_ns=ch.t0_ns,
                    dt_ns=ch.dt_ns,
                    ref=ch.ref[arm],
                    fields=ch.fields,
                )
            )
            rs.counters["chunks"] += 1
        return len(self.cfg.arms)
