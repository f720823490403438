"""Record a running graph to MCAP (what `ros2 bag` and Foxglove open) and read it back.

File format, as rosbag2's MCAP storage writes it: profile ``ros2``; one schema per message type
with encoding ``ros2msg`` and the full message definition text (the type's ``.msg`` followed by
every nested type as ``MSG: pkg/Type`` blocks after a line of 80 ``=``); one channel per topic with
message encoding ``cdr``; each message's data is the CDR bytes exactly as they came off the wire
(raw subscriptions: nothing is deserialised while recording). log_time is the wall-clock receive
time (ns); the amb header inside each Float64MultiArray keeps seq and the sample time.

Nothing is lost, and what is on disk stays readable:

- the recorder subscribes reliable, with the publishers' durability (the latched topics
  transient local, so their last message is recorded however late the recorder joins), and a
  keep-last queue of :data:`QUEUE_DEPTH` messages per topic, seconds of the fastest topic: a
  recorder that falls behind for a while catches up, it does not drop;
- every ``flush_period_s`` (0.5 s) the chunk in progress is written to the file, so when the
  recording process is killed the file holds everything up to the last flush; such a file has
  no summary (MCAP's footer is written at the end) and is read sequentially
  (:func:`read_recording` does, ``mcap.reader.NonSeekingReader`` and ``mcap recover`` do);
- at the end, before the summary, a metadata record ``amb_recorder`` says per topic how many
  messages came, the first and last seq, how many samples are missing (seq gaps beyond the
  topic's stride) and how many came twice (lockstep re-sends), and ``dropped`` in total.

:class:`McapRecorder` (no rclpy) writes; :class:`Recorder` is the rclpy node that subscribes to
every amb ``Float64MultiArray`` topic of a namespace and ``/diagnostics``;
:func:`read_recording` returns the messages per topic, with the Float64MultiArray payloads as
arrays (:meth:`TopicRecord.samples`).
"""

from __future__ import annotations

import os
import re
import struct
import sys
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

# Recorder is built on first access (module __getattr__), so importing this needs no rclpy.
__all__ = [  # noqa: F822
    "AMB_TOPICS",
    "DIAGNOSTIC_ARRAY",
    "FLOAT64_MULTI_ARRAY",
    "LATCHED_TOPICS",
    "QUEUE_DEPTH",
    "SUMMARY_METADATA",
    "McapRecorder",
    "Recorder",
    "Recording",
    "RecordingError",
    "TopicRecord",
    "TopicSamples",
    "decode_float64_multiarray",
    "message_definition",
    "read_recording",
]

FLOAT64_MULTI_ARRAY = "std_msgs/msg/Float64MultiArray"
DIAGNOSTIC_ARRAY = "diagnostic_msgs/msg/DiagnosticArray"
#: The Float64MultiArray topics of a namespace (DESIGN.md), relative to it.
AMB_TOPICS = ("plant_sim/gaps", "plant_sim/truth", "plant_sim/disturbance", "sensors/position",
              "controller/reference", "controller/command", "controller/state",
              "actuators/current_ref", "controller/machine_state", "controller/vibration",
              "controller/workpiece", "plant_sim/workpiece")
#: The latched ones (transient local: the last message is kept for late joiners).
LATCHED_TOPICS = ("controller/machine_state", "controller/workpiece", "plant_sim/workpiece")
#: Messages the recorder's queue holds per topic (5 s of a 2 kHz topic).
QUEUE_DEPTH = 10000
#: Name of the metadata record with what was recorded and what is missing.
SUMMARY_METADATA = "amb_recorder"
_SEPARATOR = "=" * 80
_PRIMITIVES = {"bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16",
               "int32", "uint32", "int64", "uint64", "string", "wstring"}


class RecordingError(ValueError):
    """A file, message definition or topic the recorder or reader cannot handle."""


# -- message definitions --------------------------------------------------------------------------
def _share_dirs() -> list[Path]:
    prefixes = [p for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    prefixes.append(sys.prefix)
    return [Path(p) / "share" for p in prefixes]


def _msg_text(package: str, name: str) -> str:
    for share in _share_dirs():
        path = share / package / "msg" / f"{name}.msg"
        if path.is_file():
            return path.read_text()
    raise RecordingError(f"message definition {package}/msg/{name}.msg not found under "
                         f"{', '.join(str(s) for s in _share_dirs())}")


def _field_types(text: str, package: str) -> list[tuple[str, str]]:
    """(package, name) of the non-primitive field types of a .msg text, in order."""
    out = []
    for line in text.splitlines():
        tokens = line.split("#", 1)[0].split()
        if len(tokens) < 2:
            continue
        base = re.sub(r"<=\d+", "", re.sub(r"\[.*\]$", "", tokens[0]))  # arrays, bounds
        if base in _PRIMITIVES:
            continue
        if base == "Header":
            out.append(("std_msgs", "Header"))
        elif "/" in base:
            parts = base.split("/")
            out.append((parts[0], parts[-1]))
        else:
            out.append((package, base))
    return out


def message_definition(type_name: str) -> str:
    """The ros2msg definition text of a type ("pkg/msg/Name") with its nested types appended."""
    parts = type_name.split("/")
    if len(parts) != 3 or parts[1] != "msg":
        raise RecordingError(f"message type: expected 'package/msg/Name', got {type_name!r}")
    package, name = parts[0], parts[2]
    main = _msg_text(package, name)
    seen, blocks = set(), []

    def visit(pkg: str, text: str) -> None:
        for dep in _field_types(text, pkg):
            if dep in seen:
                continue
            seen.add(dep)
            dep_text = _msg_text(*dep)
            blocks.append(f"{_SEPARATOR}\nMSG: {dep[0]}/{dep[1]}\n{dep_text}")
            visit(dep[0], dep_text)

    visit(package, main)
    return "\n".join([main.rstrip("\n")] + [b.rstrip("\n") for b in blocks]) + "\n"


# -- writing --------------------------------------------------------------------------------------
class McapRecorder:
    """Writes CDR messages to an MCAP file, one channel per topic (no rclpy needed).

    Use as a context manager or call :meth:`close`; the file is only complete after it.
    """

    def __init__(self, path: str | Path, library: str = "amb_analysis.recording",
                 chunk_size: int = 256 * 1024):
        from mcap.writer import Writer

        self.path = Path(path)
        self._file = open(self.path, "wb")  # noqa: SIM115 (held until close())
        self._writer = Writer(self._file, chunk_size=chunk_size)
        self._writer.start(profile="ros2", library=library)
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._sequence: dict[str, int] = {}
        self.counts: dict[str, int] = {}
        self._closed = False

    def _channel(self, topic: str, type_name: str) -> int:
        channel = self._channels.get(topic)
        if channel is None:
            schema = self._schemas.get(type_name)
            if schema is None:
                schema = self._writer.register_schema(
                    name=type_name, encoding="ros2msg",
                    data=message_definition(type_name).encode())
                self._schemas[type_name] = schema
            channel = self._writer.register_channel(topic=topic, message_encoding="cdr",
                                                    schema_id=schema)
            self._channels[topic] = channel
            self._sequence[topic] = 0
            self.counts[topic] = 0
        return channel

    def add_topic(self, topic: str, type_name: str) -> None:
        """Register a channel before its first message (so an empty topic is still listed)."""
        self._channel(topic, type_name)

    def write(self, topic: str, type_name: str, cdr: bytes, log_time_ns: int | None = None,
              publish_time_ns: int | None = None) -> None:
        """One serialised message (CDR bytes with their 4-byte encapsulation header)."""
        if self._closed:
            raise RecordingError(f"{self.path}: recording already closed")
        channel = self._channel(topic, type_name)
        log_time = time.time_ns() if log_time_ns is None else int(log_time_ns)
        self._writer.add_message(channel_id=channel, log_time=log_time, data=bytes(cdr),
                                 publish_time=log_time if publish_time_ns is None
                                 else int(publish_time_ns), sequence=self._sequence[topic])
        self._sequence[topic] += 1
        self.counts[topic] += 1

    @property
    def closed(self) -> bool:
        return self._closed

    def flush(self) -> None:
        """Write the chunk in progress to the file (what is written survives a killed process)."""
        if not self._closed:
            self._writer.flush()

    def add_metadata(self, name: str, values: dict[str, str]) -> None:
        """A metadata record (string keys and values), listed in the file's summary."""
        self._writer.add_metadata(name, {str(k): str(v) for k, v in values.items()})

    def close(self, metadata: dict[str, str] | None = None) -> None:
        """Finish the file: ``metadata`` as the :data:`SUMMARY_METADATA` record, then the
        summary (schemas, channels, statistics, indexes) and the footer."""
        if not self._closed:
            if metadata is not None:
                self._writer.flush()
                self.add_metadata(SUMMARY_METADATA, metadata)
            self._closed = True
            self._writer.finish()
            self._file.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _recorder_node_class():
    """Build the rclpy Recorder class on first use (keeps this module importable without ROS)."""
    from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
    from rclpy.clock import Clock, ClockType
    from rclpy.node import Node
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    from std_msgs.msg import Float64MultiArray

    def profile(reliable: bool = True, latched: bool = False) -> QoSProfile:
        return QoSProfile(
            depth=QUEUE_DEPTH, history=HistoryPolicy.KEEP_LAST,
            reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
            durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)

    class Recorder(Node):
        """Records the amb Float64MultiArray topics of a namespace and /diagnostics to MCAP.

        Subscriptions are raw (CDR bytes straight into the file), reliable, with a deep queue
        (:data:`QUEUE_DEPTH`), transient local for :data:`LATCHED_TOPICS`; a topic found later
        under the namespace (a discovery timer) gets what its publishers offer (reliable if all
        are, transient local if all are), as ``ros2 bag record`` does. Reliable with keep-last
        publishers never holds a publisher up: the control path's writers do not wait for
        anyone. With ``fast_path=True`` the subscriptions are in a
        :class:`amb_ros.executor.FastPathGroup` and a ControlLoop takes every message as it
        comes (then only a ControlLoop spins them); otherwise any executor serves them. The
        file is flushed every `flush_period_s` of wall time; :meth:`close` writes the summary
        with what was received and what is missing (module docstring).

        Parameters
        ----------
        path : output file (.mcap)
        namespace : graph namespace ("amb")
        topics : relative topic names (default: :data:`AMB_TOPICS`)
        diagnostics : also record ``/diagnostics``
        discover_period_s : period of the topic discovery (s); 0 disables it
        fast_path : subscriptions in a FastPathGroup (taken as they come under a ControlLoop)
        flush_period_s : wall-clock period of writing the chunk in progress to the file
        """

        def __init__(self, path, namespace: str = "amb", topics: Iterable[str] | None = None,
                     diagnostics: bool = True, discover_period_s: float = 1.0,
                     fast_path: bool = False, flush_period_s: float = 0.5, **kwargs):
            super().__init__("recorder", namespace=namespace, **kwargs)
            self.output = McapRecorder(path)
            self._ns = "/" + namespace.strip("/") if namespace.strip("/") else ""
            self._timer_group = MutuallyExclusiveCallbackGroup()
            if fast_path:
                from amb_ros.executor import FastPathGroup
                self._group = FastPathGroup()
            else:
                self._group = self._timer_group
            self._subscribed: set[str] = set()
            self._seq_stats: dict[str, _SeqStats] = {}
            self._started = time.monotonic()
            self._latched = {f"{self._ns}/{t}" for t in LATCHED_TOPICS}
            self._known = {f"{self._ns}/{t}" for t in AMB_TOPICS}
            for topic in (AMB_TOPICS if topics is None else topics):
                self._subscribe(f"{self._ns}/{topic.strip('/')}", FLOAT64_MULTI_ARRAY)
            if diagnostics:
                from diagnostic_msgs.msg import DiagnosticArray
                self._subscribe("/diagnostics", DIAGNOSTIC_ARRAY, DiagnosticArray,
                                QoSProfile(depth=100, history=HistoryPolicy.KEEP_LAST))
            steady = Clock(clock_type=ClockType.STEADY_TIME)
            if discover_period_s > 0:
                self.create_timer(discover_period_s, self._discover,
                                  callback_group=self._timer_group, clock=steady)
            if flush_period_s > 0:
                self.create_timer(flush_period_s, self.output.flush,
                                  callback_group=self._timer_group, clock=steady)

        def _qos(self, topic: str) -> QoSProfile:
            if topic in self._latched:
                return profile(latched=True)
            if topic in self._known:
                return profile()
            offered = [i.qos_profile for i in self.get_publishers_info_by_topic(topic)]
            return profile(
                reliable=all(q.reliability == ReliabilityPolicy.RELIABLE for q in offered),
                latched=bool(offered) and all(
                    q.durability == DurabilityPolicy.TRANSIENT_LOCAL for q in offered))

        def _subscribe(self, topic: str, type_name: str, msg_type=Float64MultiArray,
                       qos: QoSProfile | None = None) -> None:
            if topic in self._subscribed:
                return
            self._subscribed.add(topic)
            self.output.add_topic(topic, type_name)
            self.create_subscription(msg_type, topic,
                                     lambda data, t=topic, n=type_name: self._on_message(t, n, data),
                                     qos or self._qos(topic), callback_group=self._group,
                                     raw=True)

        def _on_message(self, topic: str, type_name: str, data: bytes) -> None:
            self.output.write(topic, type_name, data)
            if type_name == FLOAT64_MULTI_ARRAY:
                seq = _cdr_seq(data)
                if seq is not None:
                    stats = self._seq_stats.get(topic)
                    if stats is None:
                        stats = self._seq_stats[topic] = _SeqStats()
                    stats.add(seq)

        def _discover(self) -> None:
            prefix = self._ns + "/"
            for name, types in self.get_topic_names_and_types():
                if name.startswith(prefix) and FLOAT64_MULTI_ARRAY in types:
                    self._subscribe(name, FLOAT64_MULTI_ARRAY)

        @property
        def missed(self) -> dict[str, int]:
            """Samples not received per topic: seq gaps beyond the topic's own stride
            (decimation), counted from its first to its last message."""
            return {t: m for t, st in self._seq_stats.items() if (m := st.missed) > 0}

        @property
        def message_count(self) -> int:
            return sum(self.output.counts.values())

        def summary(self) -> dict[str, str]:
            """What the file's ``amb_recorder`` metadata record says (string values)."""
            out = {"messages": str(self.message_count),
                   "dropped": str(sum(self.missed.values())),
                   "queue_depth": str(QUEUE_DEPTH)}
            for topic, count in sorted(self.output.counts.items()):
                out[f"{topic}.received"] = str(count)
                stats = self._seq_stats.get(topic)
                if stats is not None and stats.first is not None:
                    out[f"{topic}.first_seq"] = str(stats.first)
                    out[f"{topic}.last_seq"] = str(stats.last)
                    out[f"{topic}.missing"] = str(stats.missed)
                    out[f"{topic}.repeated"] = str(stats.repeated)
            return out

        def status_line(self) -> str:
            """One line for a progress display (stderr) and the end of a run."""
            elapsed = time.monotonic() - self._started
            missed = sum(self.missed.values())
            return (f"recording {self.output.path.name}: {self.message_count} messages on "
                    f"{len(self.output.counts)} topics in {elapsed:.0f} s, "
                    + (f"{missed} samples not received (seq gaps)" if missed
                       else "nothing dropped"))

        def drain(self, quiet_s: float = 0.3, timeout_s: float = 5.0) -> int:
            """Take what is still queued for the recorder (after the graph's loop has ended):
            spin a ControlLoop of this node alone until nothing came for `quiet_s` (at most
            `timeout_s`). Returns the number of messages taken."""
            from amb_ros.executor import ControlLoop

            if self.output.closed or not self.context.ok():
                return 0
            start_count = self.message_count
            seen = [start_count, time.monotonic()]
            deadline = time.monotonic() + timeout_s

            def quiet() -> bool:
                now = time.monotonic()
                if self.message_count != seen[0]:
                    seen[:] = [self.message_count, now]
                return now - seen[1] >= quiet_s or now >= deadline

            loop = ControlLoop([self], self.context)
            try:
                loop.spin(until=quiet)
            finally:
                loop.destroy()
            return self.message_count - start_count

        def close(self) -> None:
            """Finish the file with the summary (also done by destroy_node)."""
            if not self.output.closed:
                self.output.close(self.summary())

        def destroy_node(self):
            self.close()
            return super().destroy_node()

    return Recorder


def __getattr__(name):  # lazy: `from amb_analysis.recording import Recorder` needs rclpy
    if name == "Recorder":
        cls = _recorder_node_class()
        globals()["Recorder"] = cls
        return cls
    raise AttributeError(name)


class _SeqStats:
    """First, last, count of distinct seqs, repeats and stride (smallest step) of one topic."""

    def __init__(self):
        self.first = self.last = None
        self.count = 0
        self.repeated = 0
        self.stride = None

    def add(self, seq: int) -> None:
        last = self.last
        if last is None:
            self.first = self.last = seq
            self.count = 1
        elif seq > last:
            step = seq - last
            if self.stride is None or step < self.stride:
                self.stride = step
            self.last = seq
            self.count += 1
        else:  # a re-send of a sample (lockstep), or a restarted publisher
            self.repeated += 1

    @property
    def missed(self) -> int:
        if self.stride is None:
            return 0
        return max(0, (self.last - self.first) // self.stride + 1 - self.count)


def _cdr_seq(data: bytes) -> int | None:
    """seq (data[0]) of a CDR Float64MultiArray, without deserialising the rest."""
    try:
        values = decode_float64_multiarray(data)[1]
    except (ValueError, IndexError):
        return None
    return int(values[0]) if values.size else None


def decode_float64_multiarray(data: bytes) -> tuple[list[str], np.ndarray]:
    """(dim labels, data) of a little-endian CDR std_msgs/Float64MultiArray."""
    buf = memoryview(data)
    if len(buf) < 4 or buf[1] != 1:  # encapsulation: CDR_LE
        raise ValueError("not little-endian CDR")
    body = buf[4:]
    pos = 0

    def align(n):
        nonlocal pos
        pos += (-pos) % n

    def u32():
        nonlocal pos
        align(4)
        value = int.from_bytes(body[pos:pos + 4], "little")
        pos += 4
        return value

    labels = []
    for _ in range(u32()):
        length = u32()
        labels.append(bytes(body[pos:pos + length - 1]).decode())
        pos += length
        u32()  # size
        u32()  # stride
    u32()  # data_offset
    n = u32()
    align(8)
    values = np.frombuffer(body[pos:pos + 8 * n], dtype="<f8")
    if values.size != n:
        raise ValueError("truncated data")
    return labels, values


# -- reading --------------------------------------------------------------------------------------
@dataclass
class TopicSamples:
    """Float64MultiArray messages of one topic as arrays (amb header layout, amb_msgs_py).

    seq, t_sample (s), t_origin_wall (s), log_time_s (receive wall time): (n,);
    values: (n, size) payload; names/units: of the payload elements, from the layout label.
    """

    seq: np.ndarray
    t_sample: np.ndarray
    t_origin_wall: np.ndarray
    log_time_s: np.ndarray
    values: np.ndarray
    names: tuple
    units: tuple

    def column(self, name: str) -> np.ndarray:
        return self.values[:, self.names.index(name)]


@dataclass
class TopicRecord:
    """All messages of one topic: type, log times (ns) and the decoded messages."""

    topic: str
    type_name: str
    log_time_ns: list = field(default_factory=list)
    messages: list = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.messages)

    def samples(self) -> TopicSamples:
        """The Float64MultiArray payloads as arrays (header split off, names from the label)."""
        if self.type_name != FLOAT64_MULTI_ARRAY:
            raise RecordingError(f"{self.topic}: {self.type_name} is not a Float64MultiArray")
        if not self.messages:
            raise RecordingError(f"{self.topic}: no messages")
        label = self.messages[0].layout.dim[0].label if self.messages[0].layout.dim else ""
        # "name[unit],..." (a unit may itself hold commas: "mode[0=cascade,1=...]")
        elements = re.findall(r"([^,\[\]]+)\[([^\]]*)\]", label)[3:]
        names = tuple(n for n, _ in elements)
        units = tuple(u for _, u in elements)
        width = 3 + len(names)
        rows = [np.asarray(m.data, dtype=float) for m in self.messages]
        rows = [r for r in rows if r.size == width]
        data = np.array(rows).reshape(-1, width)
        log_s = np.asarray(self.log_time_ns, dtype=float)[:data.shape[0]] * 1e-9
        return TopicSamples(data[:, 0].astype(np.int64), data[:, 1], data[:, 2], log_s,
                            data[:, 3:], names, units)


class Recording(dict):
    """topic -> :class:`TopicRecord` of one MCAP file.

    ``complete``: the file was finished (it has a summary); False for the file of a recorder
    that was killed, read up to its last flush. ``summary``: the recorder's
    :data:`SUMMARY_METADATA` record (empty if the file has none).
    """

    complete: bool = True
    summary: dict

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.summary = {}

    def samples(self, topic: str) -> TopicSamples:
        """`TopicRecord.samples` of a topic given in full or by its end (e.g. "plant_sim/truth")."""
        return self[self.find(topic)].samples()

    def find(self, topic: str) -> str:
        if topic in self:
            return topic
        matches = [t for t in self if t.endswith("/" + topic.strip("/"))]
        if len(matches) != 1:
            raise KeyError(f"topic {topic!r}: {'not recorded' if not matches else 'ambiguous'} "
                           f"(recorded: {', '.join(sorted(self))})")
        return matches[0]


def read_recording(path: str | Path, topics: Iterable[str] | None = None,
                   progress: Callable[[int, int], None] | None = None) -> Recording:
    """Messages per topic of an MCAP file (decoded from the schemas stored in the file).

    Parameters
    ----------
    topics : only these full topic names (default: all)
    progress : called as ``progress(done, total)`` every 5000 messages and at the end
    """
    from mcap.exceptions import McapError
    from mcap.reader import NonSeekingReader, make_reader
    from mcap_ros2.decoder import DecoderFactory

    path = Path(path)
    if not path.is_file():
        raise RecordingError(f"{path}: no such file")
    wanted = None if topics is None else set(topics)
    out = Recording()
    with open(path, "rb") as fh:
        try:
            reader = make_reader(fh, decoder_factories=[DecoderFactory()])
            summary = reader.get_summary()
        except (McapError, ValueError, EOFError, struct.error):
            summary = None
        if summary is None:  # not finished (the recorder was killed): read it in order
            fh.seek(0)
            out.complete = False
            reader = NonSeekingReader(fh, decoder_factories=[DecoderFactory()])
            total = 0
        else:
            total = summary.statistics.message_count if summary.statistics else 0
            for channel in summary.channels.values():
                if wanted is None or channel.topic in wanted:
                    schema = summary.schemas.get(channel.schema_id)
                    out[channel.topic] = TopicRecord(channel.topic, schema.name if schema else "")
            for metadata in reader.iter_metadata():
                if metadata.name == SUMMARY_METADATA:
                    out.summary = dict(metadata.metadata)
        done = 0
        messages = reader.iter_decoded_messages(
            topics=None if wanted is None else sorted(wanted), log_time_order=out.complete)
        try:
            for schema, channel, message, decoded in messages:
                record = out.get(channel.topic)
                if record is None:
                    record = out[channel.topic] = TopicRecord(channel.topic, schema.name)
                record.log_time_ns.append(message.log_time)
                record.messages.append(decoded)
                done += 1
                if progress is not None and done % 5000 == 0:
                    progress(done, total)
        except (McapError, EOFError, struct.error) as err:
            if out.complete:
                raise RecordingError(f"{path}: {err}") from err
            # the end of what a killed recorder flushed: every message before it is whole
        if progress is not None:
            progress(done, total)
    return out
