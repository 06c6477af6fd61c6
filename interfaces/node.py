"""The node shell every component's process runs in.

A component's logic lives in its pure core; its process is a `Node` around it:
typed publishers and subscribers over Zenoh (interfaces/keys.py says which key
carries which type and how it is delivered), a liveliness token while it runs,
a periodic `ComponentStatus` with its counters, and a clean shutdown on SIGINT
or SIGTERM that closes the Zenoh session (an unclosed session keeps the
interpreter from exiting and leaves files in /dev/shm).

Bad input never crashes a node: a payload that does not decode is rejected,
counted (`rejected:<topic>`) and logged (rate-limited); an exception raised by
a subscriber callback is counted (`callback_errors:<topic>`) and logged.
"""

from __future__ import annotations

import gc
import logging
import os
import signal
import threading
import time
from collections import Counter
from collections.abc import Callable
from types import FrameType, TracebackType
from typing import Any, Generic, TypeVar, cast

import msgspec
import zenoh

from interfaces import wire
from interfaces.keys import Delivery, Keys, Topic, check_id, status_topic
from interfaces.messages import ComponentHealth, ComponentStatus, Header
from interfaces.session import ZenohSettings, open_session

M = TypeVar("M", bound=msgspec.Struct)
Clock = Callable[[], int]

_LOG_FIRST_N = 5
_LOG_EVERY_N = 1000


def _topic_label(topic: Topic) -> str:
    return f"{topic.component}/{topic.name}"


class TypedPublisher(Generic[M]):
    """Publishes one message type on one key, keeping the header's sequence number."""

    def __init__(self, node: Node, topic: Topic, key: str) -> None:
        self._node = node
        self._topic = topic
        self._seq = 0
        self._lock = threading.Lock()
        options: dict[str, Any] = {"encoding": zenoh.Encoding(wire.encoding_for(topic.message_type))}
        if topic.delivery is Delivery.COMMAND:
            options.update(express=True, priority=zenoh.Priority.INTERACTIVE_HIGH,
                           congestion_control=zenoh.CongestionControl.DROP)
        elif topic.delivery is Delivery.LATEST_ONLY:
            # Express: sent at once, never held back to fill a batch (a frame is worth less every
            # millisecond); dropped, not queued, when the link is congested.
            options.update(express=True, congestion_control=zenoh.CongestionControl.DROP)
        self.key = key
        self._publisher = node.session.declare_publisher(key, **options)

    def header(self, *, source_stamp_ns: int = 0, frame_id: str = "",
               stamp_ns: int | None = None) -> Header:
        """A header with this node's clock and this publisher's next sequence number."""
        with self._lock:
            self._seq += 1
            seq = self._seq
        return Header(stamp_ns=self._node.now_ns() if stamp_ns is None else stamp_ns,
                      seq=seq, source_stamp_ns=source_stamp_ns, frame_id=frame_id)

    def publish(self, message: M) -> None:
        if not isinstance(message, self._topic.message_type):
            raise TypeError(f"{self.key} carries {self._topic.message_type.__name__}, "
                            f"not {type(message).__name__}")
        payload = wire.encode(message)  # raises EncodeError on NaN etc.: never sent
        self._publisher.put(payload)
        self._node.count(f"published:{_topic_label(self._topic)}")

    def forward(self, message: M, payload: zenoh.ZBytes) -> None:
        """Publish a received sample's payload as it came (no copy, no re-encoding).

        `message` is that payload decoded and validated (LatestSubscription.take_with_payload):
        it is what is published, so it must be of this publisher's type; its header (stamps
        and sequence number) is the original sender's.
        """
        if not isinstance(message, self._topic.message_type):
            raise TypeError(f"{self.key} carries {self._topic.message_type.__name__}, "
                            f"not {type(message).__name__}")
        self._publisher.put(payload)
        self._node.count(f"published:{_topic_label(self._topic)}")

    def undeclare(self) -> None:
        self._publisher.undeclare()


class LatestSubscription(Generic[M]):
    """A ring of one: keeps only the newest sample, decodes it when taken.

    Samples overwritten before they were taken are counted as dropped
    (`dropped:<topic>`): for images that is the intended behaviour, and the count
    says how far behind the consumer runs.  The payload is kept as Zenoh delivered
    it and copied out only when taken, so a dropped frame is never copied.
    """

    def __init__(self, node: Node, topic: Topic, key: str) -> None:
        self._node = node
        self._topic = topic
        self._label = _topic_label(topic)
        self.key = key
        self._condition = threading.Condition()
        self._pending: tuple[zenoh.ZBytes, str, int] | None = None
        # Of the last message taken: when Zenoh handed it over, when the taker woke up with it, and when it
        # was decoded [time.monotonic_ns]; a consumer's own latency budget starts here (matcher node).
        self.arrived_ns = self.woke_ns = self.decoded_ns = 0
        self._subscriber = node.session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        arrived = time.monotonic_ns()
        payload = sample.payload
        encoding = str(sample.encoding)
        with self._condition:
            if self._pending is not None:
                self._node.count(f"dropped:{self._label}")
            self._pending = (payload, encoding, arrived)
            self._condition.notify_all()

    def take(self, timeout_s: float | None = None) -> M | None:
        """The newest valid message, waiting up to timeout_s; None if none came (or it was bad)."""
        taken = self.take_with_payload(timeout_s)
        return None if taken is None else taken[0]

    def take_with_payload(self, timeout_s: float | None = None) -> tuple[M, zenoh.ZBytes] | None:
        """The newest valid message and its payload as received (to forward it without re-encoding)."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        with self._condition:
            while self._pending is None:
                remaining = None if deadline is None else deadline - time.monotonic()
                if remaining is not None and remaining <= 0:
                    return None
                if self._node.stop_requested:
                    return None
                self._condition.wait(timeout=0.1 if remaining is None else min(remaining, 0.1))
            payload, encoding, self.arrived_ns = self._pending
            self._pending = None
        self.woke_ns = time.monotonic_ns()
        message = self._node._decode(self._topic, self.key, payload.to_bytes(), encoding)  # noqa: SLF001
        self.decoded_ns = time.monotonic_ns()
        return None if message is None else (cast(M, message), payload)

    def undeclare(self) -> None:
        self._subscriber.undeclare()


class Node:
    """One component's process: a Zenoh session, its identity, health and shutdown."""

    def __init__(
        self,
        component: str,
        robot_id: str,
        settings: ZenohSettings | None = None,
        *,
        status_period_s: float = 1.0,
        clock: Clock = time.time_ns,
        install_signal_handlers: bool = True,
        session: zenoh.Session | None = None,
    ) -> None:
        """`session`: another node's, to share (several identities in one process, e.g. each robot's
        simulator in a shared world); it stays open when this node closes. None: a session of its own."""
        self.component = check_id(component)
        self.keys = Keys(robot_id)
        self.robot_id = robot_id
        self.log = logging.getLogger(f"objservo.{component}")
        self._clock = clock
        self._stop = threading.Event()
        self._counters: Counter[str] = Counter()
        self._counter_lock = threading.Lock()
        self._health = ComponentHealth.STARTING
        self._detail = ""
        self._ready_token: zenoh.LivelinessToken | None = None
        self._closed = False
        self._subscribers: list[object] = []
        self._owns_session = session is None
        self.session = open_session(settings or ZenohSettings.from_environment()) if session is None else session
        self._token = self.session.liveliness().declare_token(self.keys.liveliness(component))
        self._status = TypedPublisher[ComponentStatus](
            self, status_topic(component), self.keys.status(component))
        self._status_period_s = status_period_s
        self._status_thread = threading.Thread(target=self._status_loop, name=f"{component}-status",
                                               daemon=True)
        self._status_thread.start()
        if install_signal_handlers and threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGTERM, self._on_signal)
            signal.signal(signal.SIGINT, self._on_signal)

    # --- time and counters ---------------------------------------------------------

    def now_ns(self) -> int:
        return self._clock()

    def count(self, name: str, increment: int = 1) -> None:
        with self._counter_lock:
            self._counters[name] += increment

    def counters(self) -> dict[str, int]:
        with self._counter_lock:
            return dict(self._counters)

    # --- pub/sub -------------------------------------------------------------------

    def publisher(self, topic: Topic, robot_id: str | None = None) -> TypedPublisher:
        return TypedPublisher(self, topic, topic.key(robot_id or self.robot_id))

    def subscribe(self, topic: Topic, callback: Callable[[M], None],
                  robot_id: str | None = None) -> None:
        """Every valid message to `callback`, on Zenoh's thread; bad ones counted, not delivered."""
        key = topic.key(robot_id or self.robot_id)
        label = _topic_label(topic)

        def on_sample(sample: zenoh.Sample) -> None:
            message = self._decode(topic, key, sample.payload.to_bytes(), str(sample.encoding))
            if message is None:
                return
            try:
                callback(cast(M, message))
            except Exception:  # a callback bug must not kill the node; it is counted and logged
                self.count(f"callback_errors:{label}")
                self.log.exception("callback for %s failed", key)

        self._subscribers.append(self.session.declare_subscriber(key, on_sample))

    def on_component_gone(self, components: tuple[str, ...], callback: Callable[[str], None]) -> None:
        """callback(component) as soon as one of this robot's `components` ends: its process's liveliness
        token (declared by its Node) is dropped when it exits or its session dies (kill -9 included, once
        its link closes) — milliseconds, where a stream that stops is noticed only after its timeout."""
        for component in components:
            def on_token(sample: zenoh.Sample, component: str = component) -> None:
                if sample.kind == zenoh.SampleKind.DELETE:
                    try:
                        callback(component)
                    except Exception:  # as for subscriptions: counted and logged, never fatal
                        self.count(f"callback_errors:{component}/alive")
                        self.log.exception("callback for the end of %s failed", component)

            self._subscribers.append(self.session.liveliness().declare_subscriber(
                self.keys.liveliness(component), on_token))

    def latest(self, topic: Topic, robot_id: str | None = None) -> LatestSubscription:
        subscription: LatestSubscription = LatestSubscription(
            self, topic, topic.key(robot_id or self.robot_id))
        self._subscribers.append(subscription)
        return subscription

    def _decode(self, topic: Topic, key: str, payload: bytes, encoding: str) -> msgspec.Struct | None:
        label = _topic_label(topic)
        try:
            message = wire.decode(payload, topic.message_type, key=key, encoding=encoding)
        except wire.DecodeError as error:
            self.count(f"rejected:{label}")
            rejected = self.counters()[f"rejected:{label}"]
            if rejected <= _LOG_FIRST_N or rejected % _LOG_EVERY_N == 0:
                self.log.warning("rejected message #%d: %s", rejected, error)
            return None
        self.count(f"received:{label}")
        return message

    # --- health and lifetime -------------------------------------------------------

    def set_health(self, health: ComponentHealth, detail: str = "") -> None:
        changed = health != self._health or detail != self._detail
        self._health, self._detail = health, detail
        if changed:
            self.publish_status()

    def mark_ready(self, detail: str = "ready") -> None:
        """Declare the expensive start-up done: the ready token, health OK, a status at once.

        Call it after loading models, compiling kernels, opening devices and declaring
        subscriptions, so a launcher that waits for it starts the world on a warm system.
        """
        if self._ready_token is None:
            # What start-up made (modules, models, OpenCV's and Zenoh's objects) lives as long as the
            # process: frozen, the cyclic collector no longer walks it. Unfrozen, a full collection
            # here costs ~7 ms (a tracked frame's whole budget) and the collector took ~10 % of the
            # matcher's main thread in `objservo bench pipeline` (py-spy).
            gc.freeze()
            self._ready_token = self.session.liveliness().declare_token(self.keys.ready(self.component))
            self.log.info("ready: %s", detail)
        self.set_health(ComponentHealth.OK, detail)
        self.publish_status()

    @property
    def ready(self) -> bool:
        return self._ready_token is not None

    def publish_status(self) -> None:
        status = ComponentStatus(header=self._status.header(), component=self.component,
                                 health=self._health, detail=self._detail[:4096],
                                 counters=self.counters(), pid=os.getpid(), ready=self.ready)
        try:
            self._status.publish(status)
        except (zenoh.ZError, wire.EncodeError) as error:
            self.log.warning("status not published: %s", error)

    def _status_loop(self) -> None:
        while not self._stop.wait(self._status_period_s):
            self.publish_status()

    def _on_signal(self, signum: int, _frame: FrameType | None) -> None:
        self.log.info("%s received: stopping", signal.Signals(signum).name)
        self._stop.set()

    @property
    def stop_requested(self) -> bool:
        return self._stop.is_set()

    def request_stop(self) -> None:
        self._stop.set()

    def wait(self, timeout_s: float) -> bool:
        """Sleep up to timeout_s; True as soon as a stop is requested."""
        return self._stop.wait(timeout_s)

    def spin(self) -> None:
        """Block until SIGINT/SIGTERM or request_stop()."""
        while not self._stop.wait(0.5):
            pass

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        self._health = ComponentHealth.STOPPING
        self.publish_status()
        self._status_thread.join(timeout=2.0)
        for subscriber in self._subscribers:
            try:
                subscriber.undeclare()  # type: ignore[attr-defined]
            except zenoh.ZError:
                pass
        for token in (self._ready_token, self._token):
            try:
                if token is not None:
                    token.undeclare()
            except zenoh.ZError:
                pass
        if self._owns_session:
            self.session.close()

    def __enter__(self) -> Node:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


def configure_logging(level: str = "INFO") -> None:
    """One log format for every process: the launcher prefixes the component name."""
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
