"""``bilivla sim``: the simulated endoscope in a process of its own, reached the way a cart is reached.

It stands where the cart's hardware stands, so that the edge process runs the very code of a real
cart and imports nothing of ``sim/``:

* the four simulated CiA 402 drives (``sim.drives.SimulatedCart``) on python-can's ``virtual`` bus of
  this process, served to other processes by the socketcand gateway (``sim.can_gateway``) on
  ``gateway_host:gateway_port``: the edge joins with ``can.interface = "socketcand"``;
* the phantom (``sim.phantom``) rendered at the camera rate from the positions those drives report
  (``sim.camera.SimCamera``) into the shared-memory frame ring ``ring`` (``edge_agent.frame_ring``):
  the edge reads it with ``camera.source = "shm"``, as it reads the ring ``bilivla capture`` fills
  from a real capture device;
* the phantom's ground truth (``SimTruth`` on ``bilivla/sim/<cart>/truth``), for the demo and the
  evaluation only: the truth of every frame is kept (the last ``TRUTH_FRAMES``) and, for every
  ExecutedDecision the cart publishes, the truth of the frame that step was decided on
  (``ExecutedDecision.frame_id``; the newest frame for a command without one, e.g. a pause) goes out
  with the step's ``seq``, so the demo and the evaluation pair truth and step as before; and, on
  request (``SimFrameTruth``, ``bilivla/sim/<cart>/frame-truth``), the truth of one frame by its id,
  for the evaluation's oracle.

``bilivla edge --sim`` starts this as its child (``apps.edge.Simulator``) with ``parent_pid`` set: when
that edge is gone, however it went (SIGKILL included), this process stops within ``PARENT_POLL_S``.
The gateway's port opens last, once the ring holds a frame and Zenoh is up: a caller waits for it.

The simulator computes with one thread per thread pool (``one_thread_per_pool``): the phantom is rendered
frame by frame in one thread, and NumPy's and OpenCV's BLAS and worker pools only add threads that spin
on a cart's two cores between the small array operations of a frame, beside the edge and the model server
(measured: a third more CPU per frame, and frames rendered late; docs/architecture.md).

Phantom settings (the seed, the start, the difficulty preset of ``sim.difficulty``) are fields of
``SimSettings`` and options of ``bilivla sim``; ``apps.edge.SimOptions.argv`` passes them on.
"""

from __future__ import annotations

import logging
import os
import threading
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any

import zenoh

from edge_agent.camera import Frame
from edge_agent.config import CameraConfig, CanConfig
from edge_agent.frame_ring import FrameRingWriter
from protos import pb
from services import keys
from services.config import ZenohConfig
from services.domain import Joints, Stage
from services.wire import TARGET_TO_PB, box_to_pb, joints_to_pb
from services.zenoh_session import open_session

log = logging.getLogger("bilivla.sim")

# Frames whose ground truth is kept for pairing (at 30 FPS: 10 s, far beyond any frame a step may use).
TRUTH_FRAMES = 300
# How far a capture time asked for may lie from a kept frame's stamp (frames are >= 10 ms apart).
CAPTURE_MATCH_NS = 1_000_000
# How often the simulator looks whether the edge that started it is still there.
PARENT_POLL_S = 0.2
# The drives' motion thread: 200 Hz rather than SimulatedCart's 1 kHz default (as bench/loop_latency.py
# runs it): a Python thread waking a thousand times a second takes the GIL from the renderer and the CAN
# gateway of this process; 5 ms of motion resolution is far below a frame, and the heartbeat watch
# (150 ms at a cart's defaults) is checked in the same thread.
MOTION_PERIOD_S = 0.005


@dataclass
class SimSettings:
    # The cart whose steps the ground truth is published for (bilivla/sim/<cart>/truth).
    cart_id: str = "cart-1"
    # Seed of the phantom: anatomy, lighting, appearance.
    seed: int = 0
    # The task whose random start pose the drives' zero is placed at.
    start: Stage = Stage.ENTRY_NAVIGATION
    # Seed of that start pose; None: ``seed``.
    start_seed: int | None = None
    # Phantom difficulty preset (sim.difficulty): easy, default (the evaluation's) or hard.
    difficulty: str = "default"
    # Name of the shared-memory frame ring the phantom is rendered into.
    ring: str = "bilivla-sim"
    fps: float = 30.0
    width: int = 640
    height: int = 480
    # The simulated drives' virtual CAN channel, served over socketcand on gateway_host:gateway_port.
    can_channel: str = "bilivla-cart"
    gateway_host: str = "127.0.0.1"
    gateway_port: int = 29536
    zenoh: ZenohConfig = field(default_factory=ZenohConfig)
    # Stop when this process (the edge that started the simulator) is gone; 0: run until stopped.
    parent_pid: int = 0


def truth_message(cart_id: str, seq: int, frame_id: int, truth: Any, joints: Joints) -> pb.SimTruth:
    """The phantom's ground truth ``truth`` (``sim.phantom.GroundTruth``) of frame ``frame_id`` as sent
    for step ``seq``."""
    message = pb.SimTruth(
        cart_id=cart_id,
        seq=seq,
        frame_id=frame_id,
        wall_contact=truth.wall_contact,
        entry_reached=truth.entry_reached,
        calculus_discovered=truth.calculus_discovered,
        calculus_centred=truth.calculus_centred,
        depth_mm=float(getattr(truth, "depth_mm", 0.0)),
    )
    for target, box in truth.boxes.items():
        if box is not None:
            message.boxes.add(target=TARGET_TO_PB[target], bbox=box_to_pb(box))
    message.joints.CopyFrom(joints_to_pb(joints))
    return message


class TruthLog:
    """The ground truth and drive pose of the last ``size`` frames, by frame id, with each frame's
    capture time as the ring stamped it (thread-safe)."""

    def __init__(self, size: int = TRUTH_FRAMES) -> None:
        self.size = size
        self._lock = threading.Lock()
        self._frames: OrderedDict[int, tuple[Any, Joints]] = OrderedDict()
        self._captured: OrderedDict[int, int] = OrderedDict()  # frame id -> capture time, ns

    def add(self, frame_id: int, truth: Any, joints: Joints, captured_ns: int = 0) -> None:
        with self._lock:
            self._frames[frame_id] = (truth, joints)
            self._captured[frame_id] = captured_ns
            while len(self._frames) > self.size:
                dropped, _ = self._frames.popitem(last=False)
                self._captured.pop(dropped, None)

    def exact(self, frame_id: int = 0, captured_ns: int = 0) -> tuple[int, Any, Joints] | None:
        """(frame id, truth, joints) of the frame ``frame_id``, or with none given of the frame whose
        capture time is within ``CAPTURE_MATCH_NS`` of ``captured_ns`` (the edge's Observation carries
        the ring's stamp through a float of seconds); None when that frame is not (or no longer) kept."""
        with self._lock:
            if not frame_id and captured_ns:
                near = [(abs(ns - captured_ns), fid) for fid, ns in self._captured.items()]
                best = min(near, default=None)
                if best is not None and best[0] <= CAPTURE_MATCH_NS:
                    frame_id = best[1]
            if not frame_id or frame_id not in self._frames:
                return None
            truth, joints = self._frames[frame_id]
            return frame_id, truth, joints

    def get(self, frame_id: int) -> tuple[int, Any, Joints] | None:
        """(frame id, truth, joints) of ``frame_id``; of the newest frame when it is 0 or no longer kept."""
        with self._lock:
            if frame_id in self._frames:
                truth, joints = self._frames[frame_id]
                return frame_id, truth, joints
            if not self._frames:
                return None
            newest = next(reversed(self._frames))
            truth, joints = self._frames[newest]
            return newest, truth, joints


class TruthPublisher:
    """For every ExecutedDecision of the cart, the ground truth of the frame it was decided on."""

    def __init__(self, session: zenoh.Session, cart_id: str, truths: TruthLog) -> None:
        self.cart_id = cart_id
        self.truths = truths
        self.unmatched = 0  # steps whose frame was no longer kept (the newest frame's truth went out)
        self._pub = session.declare_publisher(keys.sim_truth(cart_id))
        self._sub = session.declare_subscriber(keys.executed(cart_id), self._on_executed)

    def _on_executed(self, sample: zenoh.Sample) -> None:
        executed = pb.ExecutedDecision.FromString(sample.payload.to_bytes())
        found = self.truths.get(executed.frame_id)
        if found is None:
            return
        frame_id, truth, joints = found
        if executed.frame_id and frame_id != executed.frame_id:
            self.unmatched += 1
            log.warning("step %d was decided on frame %d, no longer kept: sent frame %d's truth", executed.seq,
                        executed.frame_id, frame_id)  # fmt: skip
        self._pub.put(truth_message(self.cart_id, executed.seq, frame_id, truth, joints).SerializeToString())

    def close(self) -> None:
        self._sub.undeclare()
        self._pub.undeclare()


class SimFrameTruth:
    """Answers ``bilivla/sim/<cart>/frame-truth?frame_id=N`` (or ``?capture_ns=N``) with the ground truth
    of that very camera frame (``Observation.frame_id`` / ``capture_mono_ns``: the ring's frame id and
    stamp, carried by the edge), for the evaluation's oracle; an error reply naming why when the frame
    is not kept (``TRUTH_FRAMES``) or the parameters are missing or malformed."""

    def __init__(self, session: zenoh.Session, cart_id: str, truths: TruthLog) -> None:
        self.cart_id, self.truths = cart_id, truths
        self.refused = 0  # queries answered with an error
        self._queryable = session.declare_queryable(keys.sim_frame_truth(cart_id), self._on_query)

    def _on_query(self, query: zenoh.Query) -> None:
        try:
            frame_id = int(query.parameters.get("frame_id") or 0)
            captured_ns = int(query.parameters.get("capture_ns") or 0)
        except ValueError:
            self._refuse(query, "frame_id and capture_ns must be integers")
            return
        if not frame_id and not captured_ns:
            self._refuse(query, "give frame_id or capture_ns")
            return
        found = self.truths.exact(frame_id, captured_ns)
        if found is None:
            self._refuse(query, f"no ground truth kept for frame {frame_id or 'captured at ' + str(captured_ns)}")
            return
        found_id, truth, joints = found
        message = truth_message(self.cart_id, 0, found_id, truth, joints)
        query.reply(query.key_expr, message.SerializeToString())

    def _refuse(self, query: zenoh.Query, reason: str) -> None:
        self.refused += 1
        log.warning("frame-truth query ?%s refused: %s", query.parameters, reason)
        query.reply_err(reason.encode())

    def close(self) -> None:
        self._queryable.undeclare()


def one_thread_per_pool() -> dict[str, int]:
    """Limit every BLAS / OpenMP pool loaded into this process (NumPy's OpenBLAS, OpenCV's own) and
    OpenCV's worker pool to one thread, from now on (``threadpoolctl``, which finds the loaded libraries;
    environment variables would have to be set before NumPy is imported). Returns the threads each pool
    had before (library prefix -> threads; ``opencv`` for cv2's pool)."""
    import cv2
    from threadpoolctl import threadpool_info, threadpool_limits

    before = {str(pool["prefix"]): int(pool["num_threads"]) for pool in threadpool_info()}
    before["opencv"] = cv2.getNumThreads()
    threadpool_limits(limits=1)
    cv2.setNumThreads(1)
    return before


def run_sim(settings: SimSettings, stop: threading.Event) -> None:
    """Run the simulator until ``stop`` is set or the parent process is gone. Raises what its parts
    raise at start (``FrameRingError``, ``OSError`` for a taken port, ``ZenohConnectError``)."""
    from sim.camera import SimCamera
    from sim.can_gateway import SocketcandGateway
    from sim.drives import SimulatedCart
    from sim.phantom import Phantom

    pools = one_thread_per_pool()
    log.debug("thread pools limited to one thread (before: %s)", pools)
    closers: list[Any] = []
    try:
        ring = FrameRingWriter.create(settings.ring, settings.width, settings.height)
        closers.append(ring.close)
        can = CanConfig(interface="virtual", channel=settings.can_channel)
        cart = SimulatedCart(can, step_period_s=MOTION_PERIOD_S)
        cart.start()
        closers.append(cart.stop)
        camera_config = CameraConfig(source="sim", fps=settings.fps, width=settings.width, height=settings.height)
        camera = SimCamera.for_cart(
            Phantom(settings.seed, difficulty=settings.difficulty),
            cart,
            camera_config,
            seed=settings.seed,
            start=settings.start,
            start_seed=settings.start_seed,
        )
        truths = TruthLog()

        def publish(frame: Frame) -> None:
            # In the camera thread, right after the render: camera.truth is this frame's.
            frame_id = ring.write(frame.image, int(frame.captured_mono * 1e9))
            truth = camera.truth
            if truth is not None:
                truths.add(frame_id, truth, camera.pose(), int(frame.captured_mono * 1e9))

        camera.add_listener(publish)
        camera.start()
        closers.append(camera.stop)
        session = open_session(settings.zenoh)
        closers.append(session.close)
        publisher = TruthPublisher(session, settings.cart_id, truths)
        closers.append(publisher.close)
        closers.append(SimFrameTruth(session, settings.cart_id, truths).close)
        gateway = SocketcandGateway(settings.can_channel, settings.gateway_host, settings.gateway_port)
        gateway.start()  # last: its port is the sign that the simulator is up
        closers.append(gateway.stop)
        log.info(
            "simulator up (pid %d): phantom seed %d (%s difficulty), start %s (seed %s), frames %dx%d at %.0f FPS "
            "into ring %r, drives on CAN channel %r via socketcand %s:%d",
            os.getpid(), settings.seed, settings.difficulty, settings.start.value, settings.start_seed,
            settings.width, settings.height,
            settings.fps, settings.ring, settings.can_channel, settings.gateway_host, gateway.port,
        )  # fmt: skip
        while not stop.wait(PARENT_POLL_S):
            if settings.parent_pid and os.getppid() != settings.parent_pid:
                log.warning("the edge that started the simulator (pid %d) is gone: stopping", settings.parent_pid)
                break
            if camera.error is not None:
                raise RuntimeError(f"the simulated camera stopped: {camera.error}") from camera.error
    finally:
        for closer in reversed(closers):
            try:
                closer()
            except Exception:
                log.exception("while stopping the simulator")
