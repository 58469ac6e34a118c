"""Record a run to MCAP off the control thread, and read a recording (whole or truncated) back.

Layout of a recording (every message JSON, every schema a Foxglove-compatible JSON Schema with
``jsonschema`` encoding, so Foxglove, ``mcap info`` and any MCAP reader open it):

=============================  =====================================================================
Topic                          One message per ...
=============================  =====================================================================
``/<controller>/pressure``     sample: t, breath, target, measured, error, command, rc_output,
                               saturated, learning (what the controller saw and did)
``/<controller>/blower``       sample: t, command (mbar, after saturation), saturated
``/<controller>/timing``       sample: t, latency_s (tick latency past its deadline)
``/<controller>/truth``        sample, only where the ground truth exists (virtual rig): p_aw,
                               p_lung, q_patient, volume, q_leak, p_out
``/<controller>/breath``       breath: the metrics of :func:`hil.metrics.breath_metrics`
``/events``                    event: t, kind, severity, message, controller, detail
``/log``                       event again, as ``foxglove.Log`` so Foxglove's Log panel lists it
=============================  =====================================================================

The controller is the first topic level (``/rc/pressure``, ``/integral/pressure``): a run that
holds the integral controller and then the RC keeps them apart without a field per message, and
a plot of one topic shows one controller. Each controller's run time ``t`` starts at 0; the log
time of a sample is the run's start (wall clock, ns) plus ``t``; the message ``sequence`` is the
sample's index within its controller's run, which is how :func:`read_run` lines the topics up.

The run's configuration, design and software versions go in as metadata records (``run``,
``recorder`` and one per nested table of the metadata) and, losslessly, as the attachment
``metadata.json``; whole files (design JSON, config TOML) as attachments under their own names.
The design's plot data (FRFs, fit, stability condition; see :func:`design_plots_json`) is the
attachment :data:`DESIGN_PLOTS_ATTACHMENT`, which ``hil view`` and ``hil report`` draw.

Durability: the logger thread closes the open chunk and flushes (and fsyncs) the file at least
every ``flush_interval_s`` (0.5 s), so a crash or SIGKILL loses at most about that, plus what is
still queued (the loop hands over a block every 0.5 s). :func:`read_run` reads such a file (no
footer, maybe a partial last chunk) up to its last whole chunk.
"""

from __future__ import annotations

import collections
import contextlib
import json
import math
import os
import platform
import re
import struct
import sys
import threading
import time
import zlib
from collections.abc import Mapping
from dataclasses import dataclass, field
from datetime import UTC, datetime
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import Any

import numpy as np

from drivers.errors import BenchError, ConfigError
from hil.records import CHANNEL_INDEX, SAMPLE_CHANNELS, RunEvent, SampleBlock, json_safe

# Bumped when the layout above changes in a way a reader must know about.
RECORDING_FORMAT_VERSION = 1
MCAP_PROFILE = ""  # no ROS profile: plain JSON messages
METADATA_ATTACHMENT = "metadata.json"
DESIGN_PLOTS_ATTACHMENT = "design_plots.json"

PRESSURE_FIELDS = (
    "t",
    "breath",
    "target",
    "measured",
    "error",
    "command",
    "rc_output",
    "saturated",
    "learning",
)
BLOWER_FIELDS = ("t", "command", "saturated")
TIMING_FIELDS = ("t", "latency_s")
TRUTH_FIELDS = ("t", "p_aw", "p_lung", "q_patient", "volume", "q_leak", "p_out")
SAMPLE_TOPICS = {
    "pressure": PRESSURE_FIELDS,
    "blower": BLOWER_FIELDS,
    "timing": TIMING_FIELDS,
    "truth": TRUTH_FIELDS,
}

_DESCRIPTIONS = {
    "t": "run time of the sample, s (k * Ts, from 0 for each controller)",
    "breath": "breath index, 0-based",
    "target": "target airway pressure, mbar",
    "measured": "measured (pilot-line) airway pressure, mbar",
    "error": "target - measured, mbar",
    "command": "blower command sent, after saturation, mbar",
    "rc_output": "repetitive-controller memory output added to the error, mbar",
    "saturated": "1 while the blower command is saturated, else 0",
    "learning": "1 while the RC memory learns, 0 while frozen or absent",
    "latency_s": "tick latency past its deadline, s (0 in lockstep and direct runs)",
    "p_aw": "true airway pressure at the patient, mbar",
    "p_lung": "lung pressure, mbar",
    "q_patient": "patient flow, L/s (positive into the lung)",
    "volume": "lung volume above rest, L",
    "q_leak": "leak flow, L/s",
    "p_out": "blower outlet pressure, mbar",
}


def _sample_schema(title: str, fields: tuple[str, ...], required: tuple[str, ...]) -> dict:
    props = {
        name: {
            "type": "integer" if name == "breath" else "number",
            "description": _DESCRIPTIONS[name],
        }
        for name in fields
    }
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": title,
        "type": "object",
        "properties": props,
        "required": list(required),
    }


SCHEMAS: dict[str, dict] = {
    "hil.Pressure": _sample_schema("hil.Pressure", PRESSURE_FIELDS, PRESSURE_FIELDS),
    "hil.Blower": _sample_schema("hil.Blower", BLOWER_FIELDS, BLOWER_FIELDS),
    "hil.Timing": _sample_schema("hil.Timing", TIMING_FIELDS, TIMING_FIELDS),
    # A truth field that is not finite is left out of its message.
    "hil.Truth": _sample_schema("hil.Truth", TRUTH_FIELDS, ("t",)),
    "hil.Breath": {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": "hil.Breath",
        "type": "object",
        "description": "Metrics of one breath (hil.metrics.breath_metrics); null where undefined",
        "properties": {
            "t": {"type": "number", "description": "run time when the breath was recorded, s"},
            "controller": {"type": "string"},
        },
        "additionalProperties": {"type": ["number", "null"]},
    },
    "hil.Event": {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": "hil.Event",
        "type": "object",
        "properties": {
            "t": {"type": "number", "description": "run time, s"},
            "kind": {"type": "string"},
            "severity": {"type": "string", "enum": ["info", "warning", "fault"]},
            "message": {"type": "string"},
            "controller": {"type": "string"},
            "detail": {"type": "object"},
        },
        "required": ["t", "kind", "severity", "message"],
    },
    # Foxglove's well-known log schema, so its Log panel shows the events.
    "foxglove.Log": {
        "title": "foxglove.Log",
        "type": "object",
        "properties": {
            "timestamp": {
                "type": "object",
                "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}},
            },
            "level": {"type": "integer", "description": "1 debug, 2 info, 3 warning, 4 error"},
            "message": {"type": "string"},
            "name": {"type": "string"},
            "file": {"type": "string"},
            "line": {"type": "integer"},
        },
    },
}
_TOPIC_SCHEMA = {
    "pressure": "hil.Pressure",
    "blower": "hil.Blower",
    "timing": "hil.Timing",
    "truth": "hil.Truth",
    "breath": "hil.Breath",
}
_LOG_LEVEL = {"info": 2, "warning": 3, "fault": 4}
_CONTROLLER_NAME = re.compile(r"^[A-Za-z0-9_.-]+$")


def sample_templates(significant_digits: int | None) -> dict[str, str]:
    """%-format templates producing one JSON object per sample, per sample topic.

    ``significant_digits=None`` writes every float as its shortest exact repr (lossless, ~2.4x
    slower to format, ~1.5x larger); an integer ``g`` writes ``%.<g>g`` (t always to 1 us).
    """
    value = "%r" if significant_digits is None else f"%.{int(significant_digits)}g"
    templates = {}
    for kind, fields in SAMPLE_TOPICS.items():
        parts = []
        for name in fields:
            if name == "breath":
                parts.append(f'"{name}":%d')
            elif name == "t" and significant_digits is not None:
                parts.append(f'"{name}":%.6f')
            else:
                parts.append(f'"{name}":{value}')
        templates[kind] = "{" + ",".join(parts) + "}"
    return templates


_ROWS = {topic: [CHANNEL_INDEX[name] for name in fields] for topic, fields in SAMPLE_TOPICS.items()}


def topic(controller: str, kind: str) -> str:
    """The topic of ``kind`` (``pressure``, ``blower``, ``timing``, ``truth``, ``breath``)."""
    return f"/{controller}/{kind}"


def software_versions() -> dict[str, str]:
    """Versions of Python, the bench and the libraries a recording depends on."""
    versions = {"python": platform.python_version(), "platform": platform.platform()}
    for dist in ("ventilator-rc-bench", "numpy", "scipy", "mcap", "rerun-sdk", "python-can"):
        try:
            versions[dist] = importlib_metadata.version(dist)
        except importlib_metadata.PackageNotFoundError:
            versions[dist] = "not installed"
    return versions


def default_recording_path(directory: str | Path = "runs", prefix: str = "run") -> Path:
    """A timestamped path ``<directory>/<prefix>-YYYYmmdd-HHMMSS.mcap`` (the run prints it)."""
    stamp = datetime.now(UTC).strftime("%Y%m%d-%H%M%S")
    return Path(directory) / f"{prefix}-{stamp}.mcap"


def _metadata_records(metadata: Mapping[str, Any]) -> dict[str, dict[str, str]]:
    """MCAP metadata is str -> str maps: one record per nested table, scalars in ``run``."""
    records: dict[str, dict[str, str]] = {"run": {}}
    for key, value in metadata.items():
        if isinstance(value, Mapping):
            records[str(key)] = {
                str(k): v if isinstance(v, str) else json.dumps(json_safe(v))
                for k, v in value.items()
            }
        else:
            records["run"][str(key)] = (
                value if isinstance(value, str) else json.dumps(json_safe(value))
            )
    return records


def _media_type(name: str) -> str:
    suffix = Path(name).suffix.lower()
    return {
        ".json": "application/json",
        ".toml": "application/toml",
        ".txt": "text/plain",
        ".csv": "text/csv",
        ".dbc": "text/plain",
        ".png": "image/png",
    }.get(suffix, "application/octet-stream")


def encode_sample_messages(
    kind: str, data: np.ndarray, first_sequence: int, start_ns: int, template: str
) -> tuple[list[int], list[int], list[bytes]]:
    """Encode one topic's messages for a block: ``(log_times_ns, sequences, json_payloads)``.

    Rows with a non-finite value go through :func:`json.dumps` with the value left out (truth) or
    ``null``; all other rows through ``template`` (from :func:`sample_templates`), which is
    about 1.5x faster than ``json.dumps``.
    """
    rows = _ROWS[kind]
    sub = data[rows]
    n = sub.shape[1]
    log_times = (np.rint(sub[0] * 1e9).astype(np.int64) + start_ns).tolist()  # int: exact ns
    finite = np.isfinite(sub)
    all_finite = finite.all(axis=0)
    cols = sub.tolist()
    if all_finite.all():
        payloads = [(template % row).encode() for row in zip(*cols, strict=True)]
        return log_times, list(range(first_sequence, first_sequence + n)), payloads
    fields = SAMPLE_TOPICS[kind]
    truth = kind == "truth"
    times, sequences, payloads = [], [], []
    for i in range(n):
        if all_finite[i]:
            payload = template % tuple(c[i] for c in cols)
        else:
            if truth and not finite[1:, i].any():
                continue  # no ground truth for this sample (hardware)
            if not finite[0, i]:
                continue  # no time, no message
            msg = {}
            for j, name in enumerate(fields):
                v = cols[j][i]
                if finite[j, i]:
                    msg[name] = int(v) if name == "breath" else v
                elif not truth:
                    msg[name] = None
            payload = json.dumps(msg)
        times.append(log_times[i])
        sequences.append(first_sequence + i)
        payloads.append(payload.encode())
    return times, sequences, payloads


# ================================================================================================
# A chunked MCAP writer that adds a whole batch of messages per call
# ================================================================================================

# Message record header: opcode u8, record length u64, channel u16, sequence u32, log time u64,
# publish time u64 (MCAP spec, "Message (op=0x05)"), packed little-endian.
_MESSAGE_HEADER = np.dtype(
    [("op", "u1"), ("length", "<u8"), ("channel", "<u2"), ("sequence", "<u4"),
     ("log_time", "<u8"), ("publish_time", "<u8")]
)  # fmt: skip
_MESSAGE_HEADER_SIZE = _MESSAGE_HEADER.itemsize  # 31
_OP_MESSAGE = 0x05
_OP_MESSAGE_INDEX = 0x07


class BatchMcapWriter:
    """A chunked, indexed MCAP writer whose hot path adds a batch of messages in one call.

    ``mcap.writer.Writer.add_message`` costs about 3 us of Python per message -- 80 % of the
    logger thread's time at four messages per sample. This writer builds a batch's message
    records with one numpy call and one ``bytes.join``, and writes every other record with the
    mcap library's own record classes. The file has the same structure as the library's (header,
    schemas and channels in the data section, zstd/lz4 chunks each followed by its message
    indexes, summary with schemas, channels, statistics, chunk/attachment/metadata indexes and
    summary offsets, footer); the tests read it with the library's seeking and streaming
    readers and compare it message for message with the library writer's file.

    Parameters
    ----------
    stream
        A binary stream open for writing (a file).
    chunk_size
        Uncompressed bytes after which the open chunk is closed.
    compression
        ``"zstd"``, ``"lz4"`` or ``""``.
    message_indexes
        Write a message index after each chunk (16 bytes per message, uncompressed). MCAP makes
        them optional: without them a reader scans the (small) chunk a time range points to.
    """

    def __init__(
        self,
        stream,
        *,
        chunk_size: int = 1 << 20,
        compression: str = "zstd",
        message_indexes: bool = True,
    ):
        from mcap.records import Statistics

        self._stream = stream
        self._message_indexes = message_indexes
        self._chunk_size = chunk_size
        self._compression = compression
        if compression == "zstd":
            import zstandard

            self._compress = zstandard.ZstdCompressor().compress
        elif compression == "lz4":
            import lz4.frame

            self._compress = lz4.frame.compress
        elif compression == "":
            self._compress = bytes
        else:
            raise ConfigError(f"unknown compression {compression!r}", accepted="zstd, lz4, none")
        self._schemas: dict[int, Any] = {}
        self._channels: dict[int, Any] = {}
        self._chunk_indexes: list = []
        self._attachment_indexes: list = []
        self._metadata_indexes: list = []
        self._stats = Statistics(
            message_count=0, schema_count=0, channel_count=0, attachment_count=0,
            metadata_count=0, chunk_count=0, message_start_time=0, message_end_time=0,
            channel_message_counts={},
        )  # fmt: skip
        self._reset_chunk()

    def _reset_chunk(self) -> None:
        self._pieces: list[bytes] = []
        self._chunk_bytes = 0
        self._chunk_start_time: int | None = None
        self._chunk_end_time = 0
        self._index_times: dict[int, list[np.ndarray]] = {}
        self._index_offsets: dict[int, list[np.ndarray]] = {}

    def _write_record(self, record) -> int:
        """Write one mcap.records record at the end of the file; return its offset."""
        from mcap.data_stream import RecordBuilder

        builder = RecordBuilder()
        record.write(builder)
        offset = self._stream.tell()
        self._stream.write(builder.end())
        return offset

    def start(self, profile: str, library: str) -> None:
        from mcap.opcode import Opcode  # noqa: F401 -- fail early if mcap is missing
        from mcap.records import Header

        self._stream.write(b"\x89MCAP0\r\n")
        self._write_record(Header(profile=profile, library=library))

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        from mcap.records import Schema

        schema = Schema(id=len(self._schemas) + 1, name=name, encoding=encoding, data=data)
        self._schemas[schema.id] = schema
        self._stats.schema_count += 1
        self._write_record(schema)
        return schema.id

    def register_channel(self, topic: str, message_encoding: str, schema_id: int) -> int:
        from mcap.records import Channel

        channel = Channel(
            id=len(self._channels) + 1, topic=topic, message_encoding=message_encoding,
            schema_id=schema_id, metadata={},
        )  # fmt: skip
        self._channels[channel.id] = channel
        self._stats.channel_count += 1
        self._write_record(channel)  # before any chunk that holds its messages
        return channel.id

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        from mcap.records import Metadata, MetadataIndex

        record = Metadata(name=name, metadata=data)
        offset = self._write_record(record)
        length = self._stream.tell() - offset
        self._metadata_indexes.append(MetadataIndex(offset=offset, length=length, name=name))
        self._stats.metadata_count += 1

    def add_attachment(
        self, create_time: int, log_time: int, name: str, media_type: str, data: bytes
    ) -> None:
        from mcap.records import Attachment, AttachmentIndex

        record = Attachment(
            create_time=create_time, log_time=log_time, name=name, media_type=media_type,
            data=data,
        )  # fmt: skip
        offset = self._write_record(record)
        self._attachment_indexes.append(
            AttachmentIndex(
                offset=offset, length=self._stream.tell() - offset, create_time=create_time,
                log_time=log_time, data_size=len(data), name=name, media_type=media_type,
            )
        )  # fmt: skip
        self._stats.attachment_count += 1

    def add_message(self, channel_id, log_time, data, publish_time, sequence=0) -> None:
        """One message (the library writer's signature): events, breaths."""
        self.add_messages(channel_id, [log_time], [sequence], [data], [publish_time])

    def add_messages(
        self,
        channel_id: int,
        log_times: list[int],
        sequences: list[int],
        payloads: list[bytes],
        publish_times: list[int] | None = None,
    ) -> None:
        """Add a batch of messages on one channel (log times in ns; publish = log if None)."""
        n = len(payloads)
        if n == 0:
            return
        lengths = np.fromiter(map(len, payloads), dtype=np.int64, count=n)
        header = np.empty(n, dtype=_MESSAGE_HEADER)
        header["op"] = _OP_MESSAGE
        header["length"] = lengths + (_MESSAGE_HEADER_SIZE - 9)
        header["channel"] = channel_id
        header["sequence"] = sequences
        header["log_time"] = log_times
        header["publish_time"] = log_times if publish_times is None else publish_times
        raw = header.tobytes()
        size = _MESSAGE_HEADER_SIZE
        parts = [None] * (2 * n)
        parts[0::2] = [raw[i : i + size] for i in range(0, n * size, size)]
        parts[1::2] = payloads
        records = b"".join(parts)
        starts = np.empty(n, dtype=np.int64)
        starts[0] = 0
        np.cumsum(lengths[:-1] + size, out=starts[1:])
        times = header["log_time"].astype(np.uint64)
        self._index_times.setdefault(channel_id, []).append(times)
        self._index_offsets.setdefault(channel_id, []).append(starts + self._chunk_bytes)
        self._pieces.append(records)
        self._chunk_bytes += len(records)
        lo, hi = int(times.min()), int(times.max())
        start = self._chunk_start_time
        self._chunk_start_time = lo if start is None else min(lo, start)
        self._chunk_end_time = max(hi, self._chunk_end_time)
        stats = self._stats
        if stats.message_count == 0:
            stats.message_start_time = lo
        stats.message_start_time = min(stats.message_start_time, lo)
        stats.message_end_time = max(stats.message_end_time, hi)
        stats.message_count += n
        counts = stats.channel_message_counts
        counts[channel_id] = counts.get(channel_id, 0) + n
        if self._chunk_bytes > self._chunk_size:
            self._finish_chunk()

    def _finish_chunk(self) -> None:
        from mcap.records import Chunk, ChunkIndex

        if not self._pieces:
            return
        data = b"".join(self._pieces)
        compressed = self._compress(data)
        chunk = Chunk(
            compression=self._compression, data=compressed,
            message_start_time=self._chunk_start_time, message_end_time=self._chunk_end_time,
            uncompressed_crc=zlib.crc32(data), uncompressed_size=len(data),
        )  # fmt: skip
        chunk_start = self._write_record(chunk)
        chunk_length = self._stream.tell() - chunk_start
        index_offsets = {}
        index_start = self._stream.tell()
        for channel_id in sorted(self._index_times) if self._message_indexes else ():
            times = np.concatenate(self._index_times[channel_id])
            offsets = np.concatenate(self._index_offsets[channel_id])
            order = np.argsort(times, kind="stable")  # message indexes are in log-time order
            entries = np.empty((times.size, 2), dtype="<u8")
            entries[:, 0] = times[order]
            entries[:, 1] = offsets[order]
            body = struct.pack("<HI", channel_id, entries.nbytes) + entries.tobytes()
            index_offsets[channel_id] = self._stream.tell()
            self._stream.write(struct.pack("<BQ", _OP_MESSAGE_INDEX, len(body)) + body)
        self._chunk_indexes.append(
            ChunkIndex(
                message_start_time=chunk.message_start_time,
                message_end_time=chunk.message_end_time,
                chunk_start_offset=chunk_start, chunk_length=chunk_length,
                message_index_offsets=index_offsets,
                message_index_length=self._stream.tell() - index_start,
                compression=self._compression, compressed_size=len(compressed),
                uncompressed_size=len(data),
            )
        )  # fmt: skip
        self._stats.chunk_count += 1
        self._reset_chunk()

    def flush(self) -> None:
        """Close the open chunk and flush the stream (not fsync)."""
        self._finish_chunk()
        self._stream.flush()

    def finish(self) -> None:
        """Close the last chunk and write the summary section and footer."""
        from mcap.data_stream import RecordBuilder
        from mcap.opcode import Opcode
        from mcap.records import DataEnd, Footer, SummaryOffset

        self._finish_chunk()
        self._write_record(DataEnd(data_section_crc=0))  # 0: not computed (allowed)
        summary_start = self._stream.tell()
        builder = RecordBuilder()
        offsets = []
        groups = (
            (Opcode.SCHEMA, list(self._schemas.values())),
            (Opcode.CHANNEL, list(self._channels.values())),
            (Opcode.STATISTICS, [self._stats]),
            (Opcode.CHUNK_INDEX, self._chunk_indexes),
            (Opcode.ATTACHMENT_INDEX, self._attachment_indexes),
            (Opcode.METADATA_INDEX, self._metadata_indexes),
        )
        for opcode, records in groups:
            start = builder.count
            for record in records:
                record.write(builder)
            offsets.append(SummaryOffset(opcode, summary_start + start, builder.count - start))
        summary_offset_start = summary_start + builder.count
        for offset in offsets:
            offset.write(builder)
        summary = builder.end()
        crc = zlib.crc32(summary)
        crc = zlib.crc32(
            struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_start, summary_offset_start), crc
        )
        self._stream.write(summary)
        self._write_record(
            Footer(
                summary_start=summary_start,
                summary_offset_start=summary_offset_start,
                summary_crc=crc,
            )
        )
        self._stream.write(b"\x89MCAP0\r\n")
        self._stream.flush()


def lower_thread_priority(increment: int) -> str:
    """Raise the calling thread's nice value by ``increment`` (Linux: per thread; threads it
    starts later, e.g. an SDK's, inherit it), so the scheduler prefers the control thread on a
    busy machine. Unprivileged, as raising niceness always is. Returns what happened, in words.
    """
    if increment <= 0 or not hasattr(os, "setpriority"):
        return "priority unchanged"
    try:
        tid = threading.get_native_id()
        os.setpriority(os.PRIO_PROCESS, tid, os.getpriority(os.PRIO_PROCESS, tid) + increment)
        return f"nice +{increment}"
    except OSError as exc:
        return f"priority unchanged ({exc.strerror})"


class Mailbox:
    """Bounded hand-off from the control thread to a sink's thread, without locks or wake-ups.

    ``put`` is a ``deque.append`` (atomic under the GIL, ~0.1 us): unlike ``queue.Queue`` it takes
    no lock and signals no condition, so the control thread never wakes the sink's thread (which
    then competes for the GIL at the worst moment); the sink's thread polls every ``poll_s``.

    Parameters
    ----------
    capacity
        Items held at most; ``put`` beyond it returns False (the caller counts the drop).
    poll_s
        How often an idle consumer looks for work, s.
    """

    def __init__(self, capacity: int, poll_s: float = 0.02):
        if capacity < 1:
            raise ConfigError(f"queue capacity {capacity}", accepted="at least 1 item")
        self.capacity = capacity
        self.poll_s = poll_s
        self._items: collections.deque = collections.deque()

    def put(self, item, *, wait: bool = False) -> bool:
        """Append ``item``; if full, return False, or with ``wait`` poll until there is room."""
        items = self._items
        if len(items) >= self.capacity:
            if not wait:
                return False
            while len(items) >= self.capacity:
                time.sleep(0.001)
        items.append(item)
        return True

    def get(self, timeout: float):
        """The oldest item, or None after ``timeout`` s without one (consumer side)."""
        items = self._items
        deadline = time.monotonic() + timeout
        while True:
            try:
                return items.popleft()
            except IndexError:
                pass
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return None
            time.sleep(min(self.poll_s, remaining))

    def __len__(self) -> int:
        return len(self._items)


# Items on the logger queue: (kind, payload).
_SLICE = 32  # samples encoded between two GIL yields (~0.2 ms of work with the batch writer)
_START, _SAMPLES, _BREATH, _EVENT, _STOP = range(5)


class McapRecorder:
    """A :class:`hil.records.RecordSink` that writes the run to an MCAP file from its own thread.

    Every ``write_*`` only enqueues (a few microseconds, no I/O, no encoding). If the bounded
    queue is full the item is dropped, counted, and recorded as a ``record_dropped`` event as soon
    as there is room: the control thread never waits on the disk.

    Parameters
    ----------
    path
        The ``.mcap`` file to create (its directory must exist; an existing file is replaced).
    queue_items
        Capacity of the queue, in items (a block of 250 samples is one item: 0.5 s of a 500 Hz
        run). The default holds 64 s of blocks.
    flush_interval_s
        Longest time between a closed chunk reaching the file, s. Also the chunk's age bound.
    chunk_size
        Uncompressed bytes after which a chunk is closed early (a large backlog, a fast run).
    compression
        ``"zstd"`` (default), ``"lz4"`` or ``"none"``.
    fsync
        ``os.fsync`` after every flush, so the data survives a power loss, not only a crash.
    block_when_full
        For runs with no deadline (lockstep, direct): wait for room instead of dropping.
    significant_digits
        Sample values are written to this many significant digits (7: 1e-5 mbar at 20 mbar, far
        below any sensor's resolution; t to 1 us), which formats 2.4x faster than exact floats.
        None writes exact shortest reprs (lossless).
    yield_gil
        Give the GIL back to the control thread every 32 samples encoded (``time.sleep(0)``,
        which also yields the CPU: ~0.1-0.3 ms each on a busy machine). Default: on unless
        ``block_when_full`` (a run with no deadlines has nobody to yield to).
    nice
        Nice increment of the logger thread, so the control thread wins the CPU (0: unchanged).
    message_indexes
        Write MCAP message indexes (optional in MCAP; readers then scan the chunk a time range
        points to). Off by default: at 16 uncompressed bytes per message they would double the
        file (measured: 240 instead of 123 MB per hour at 500 Hz).
    writer
        ``"batch"`` (default): :class:`BatchMcapWriter`, about 3x the samples per second;
        ``"mcap"``: the mcap library's ``Writer``, one ``add_message`` per message (the reference).
    wall_clock_ns
        Source of the run's start time, ns since the Unix epoch (a parameter for tests).
    """

    def __init__(
        self,
        path: str | Path,
        *,
        queue_items: int = 128,
        flush_interval_s: float = 0.5,
        chunk_size: int = 1 << 20,
        compression: str = "zstd",
        fsync: bool = True,
        block_when_full: bool = False,
        significant_digits: int | None = 7,
        writer: str = "batch",
        yield_gil: bool | None = None,
        nice: int = 5,
        message_indexes: bool = False,
        wall_clock_ns=time.time_ns,
    ):
        from mcap.writer import CompressionType, IndexType, Writer

        compressions = {
            "zstd": CompressionType.ZSTD,
            "lz4": CompressionType.LZ4,
            "none": CompressionType.NONE,
        }
        if compression not in compressions:
            raise ConfigError(
                f"unknown MCAP compression {compression!r}", accepted=", ".join(compressions)
            )
        if flush_interval_s <= 0:
            raise ConfigError("flush_interval_s must be > 0", accepted="a time in seconds > 0")
        self.path = Path(path)
        try:
            self._file = open(self.path, "wb")
        except OSError as exc:
            raise ConfigError(
                f"cannot create the recording: {exc.strerror}", where=str(path)
            ) from None
        if writer == "batch":
            self._writer = BatchMcapWriter(
                self._file,
                chunk_size=chunk_size,
                compression="" if compression == "none" else compression,
                message_indexes=message_indexes,
            )
        elif writer == "mcap":
            indexes = IndexType.ALL if message_indexes else IndexType.ALL & ~IndexType.MESSAGE
            self._writer = Writer(
                self._file,
                chunk_size=chunk_size,
                compression=compressions[compression],
                index_types=indexes,
            )
        else:
            self._file.close()
            raise ConfigError(f"unknown MCAP writer {writer!r}", accepted="batch, mcap")
        self._queue = Mailbox(queue_items)
        self._flush_interval_s = flush_interval_s
        self._fsync = fsync
        self._block_when_full = block_when_full
        self._yield_gil = (not block_when_full) if yield_gil is None else yield_gil
        self._nice = nice
        if significant_digits is not None and not 3 <= significant_digits <= 17:
            raise ConfigError(
                f"significant_digits {significant_digits} out of range", accepted="3..17 or None"
            )
        self._templates = sample_templates(significant_digits)
        self._wall_clock_ns = wall_clock_ns
        self._started = False
        self._closed = False
        self._dropped_items = 0  # written by the control thread only
        self._dropped_samples = 0
        self._reported_drops = 0  # read/written by the logger thread only
        self.error: BaseException | None = None
        # Logger-thread state.
        self._start_ns = 0
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self._sequence: dict[str, int] = {}
        self._last_t: dict[str, float] = {}
        self._event_seq = 0
        self.counts: dict[str, int] = {}
        self.samples_written = 0
        self.encode_seconds = 0.0
        self._thread = threading.Thread(
            target=self._run, name=f"mcap:{self.path.name}", daemon=True
        )
        self._thread.start()

    # ----- control thread: enqueue only ---------------------------------------------------------
    def _put(self, item: tuple, samples: int = 0) -> None:
        if self._closed:
            raise BenchError("the recorder is closed", where=str(self.path))
        if not self._queue.put(item, wait=self._block_when_full):
            self._dropped_items += 1
            self._dropped_samples += samples

    def start(self, metadata: dict[str, Any], attachments: dict[str, bytes]) -> None:
        if self._started:
            raise BenchError("start() called twice", where=str(self.path))
        self._started = True
        # Not droppable: the file must say what it is. The queue is empty at start.
        self._queue.put((_START, (dict(metadata), dict(attachments))), wait=True)

    def write_samples(self, block: SampleBlock) -> None:
        # The loop hands over a copy it no longer touches (hil.loop.RunLog.flush_block).
        self._put((_SAMPLES, block), block.data.shape[1])

    def write_breath(self, controller: str, metrics: dict[str, float]) -> None:
        self._put((_BREATH, (controller, dict(metrics))))

    def write_event(self, event: RunEvent) -> None:
        self._put((_EVENT, event))

    @property
    def dropped_samples(self) -> int:
        """Samples dropped because the queue was full (0 in a healthy run)."""
        return self._dropped_samples

    def close(self) -> None:
        """Drain the queue, write the summary and footer, close the file.

        Raises
        ------
        BenchError
            If the logger thread failed (disk full, file removed); the file holds what was
            written before that.
        """
        if self._closed:
            return
        self._closed = True
        self._queue.put((_STOP, None), wait=True)
        self._thread.join()
        if self.error is not None:
            raise BenchError(
                f"recording failed: {self.error}", where=str(self.path)
            ) from self.error

    # ----- logger thread ------------------------------------------------------------------------
    def _run(self) -> None:
        lower_thread_priority(self._nice)
        try:
            self._writer.start(
                profile=MCAP_PROFILE, library=f"hil-recorder/{RECORDING_FORMAT_VERSION}"
            )
            for name, schema in SCHEMAS.items():
                self._schemas[name] = self._writer.register_schema(
                    name=name, encoding="jsonschema", data=json.dumps(schema).encode()
                )
            last_flush = time.monotonic()
            dirty = False
            while True:
                timeout = max(0.0, self._flush_interval_s - (time.monotonic() - last_flush))
                item = self._queue.get(timeout)
                kind, payload = item if item is not None else (None, None)
                if kind == _STOP:
                    break
                if kind is not None:
                    self._handle(kind, payload)
                    dirty = True
                if self._dropped_samples + self._dropped_items > self._reported_drops:
                    self._report_drops()
                if dirty and time.monotonic() - last_flush >= self._flush_interval_s:
                    self._flush()
                    dirty = False
                    last_flush = time.monotonic()
                elif not dirty:
                    last_flush = time.monotonic()
            self._report_drops()
            self._writer.add_metadata("recording_summary", self._summary())
            self._writer.finish()
            self._file.flush()
            if self._fsync:
                os.fsync(self._file.fileno())
        except BaseException as exc:  # surfaced by close(); the control thread must not die of it
            self.error = exc
            # Keep draining so a blocking put() never waits on a dead thread.
            with contextlib.suppress(Exception):
                while True:
                    item = self._queue.get(0.1)
                    if item is not None and item[0] == _STOP:
                        break
        finally:
            with contextlib.suppress(OSError):
                self._file.close()

    def _flush(self) -> None:
        self._writer.flush()  # closes the open chunk (mcap >= 1.2) and flushes the stream
        if self._fsync:
            os.fsync(self._file.fileno())

    def _channel(self, topic_name: str, schema: str) -> int:
        channel = self._channels.get(topic_name)
        if channel is None:
            channel = self._writer.register_channel(
                topic=topic_name, message_encoding="json", schema_id=self._schemas[schema]
            )
            self._channels[topic_name] = channel
            self.counts[topic_name] = 0
        return channel

    def _handle(self, kind: int, payload: Any) -> None:
        if kind == _SAMPLES:
            self._write_block(payload)
        elif kind == _BREATH:
            self._write_breath(*payload)
        elif kind == _EVENT:
            self._write_event(payload)
        elif kind == _START:
            self._write_start(*payload)

    def _write_start(self, metadata: dict[str, Any], attachments: dict[str, bytes]) -> None:
        self._start_ns = int(self._wall_clock_ns())
        recorder = {
            "format_version": str(RECORDING_FORMAT_VERSION),
            "start_time_ns": str(self._start_ns),
            "start_time_utc": datetime.fromtimestamp(self._start_ns / 1e9, UTC).isoformat(),
            "topics": "/<controller>/{pressure,blower,timing,truth,breath}, /events, /log",
            "sample_channels": ",".join(SAMPLE_CHANNELS),
            "command_line": " ".join(sys.argv),
            **{f"version.{k}": v for k, v in software_versions().items()},
        }
        self._writer.add_metadata("recorder", recorder)
        for name, record in _metadata_records(metadata).items():
            self._writer.add_metadata(name, record)
        full = json.dumps(json_safe(metadata), indent=1, sort_keys=True).encode()
        self._writer.add_attachment(
            self._start_ns, self._start_ns, METADATA_ATTACHMENT, "application/json", full
        )
        for name, data in attachments.items():
            if isinstance(data, str):
                data = data.encode()
            self._writer.add_attachment(
                self._start_ns, self._start_ns, name, _media_type(name), bytes(data)
            )
        self._flush()  # the file explains itself from its first second

    def _write_block(self, block: SampleBlock) -> None:
        if not self._start_ns:  # start() never called: the file still gets a start and versions
            self._write_start({}, {})
        t0 = time.perf_counter()
        controller = _controller_name(block.controller)
        data = block.data
        n = data.shape[1]
        first = self._sequence.get(controller, 0)
        templates = self._templates
        batch = getattr(self._writer, "add_messages", None)
        add = self._writer.add_message
        # Encode and write in slices so the GIL goes back to the control thread every ~0.2 ms
        # (a whole 250-sample block is ~2-5 ms of Python: longer than the 2 ms tick).
        for lo in range(0, n, _SLICE):
            part = data[:, lo : lo + _SLICE]
            for kind in SAMPLE_TOPICS:
                name = topic(controller, kind)
                channel = self._channel(name, _TOPIC_SCHEMA[kind])
                log_times, sequences, payloads = encode_sample_messages(
                    kind, part, first + lo, self._start_ns, templates[kind]
                )
                if batch is not None:
                    batch(channel, log_times, sequences, payloads)
                else:
                    for log_time, seq, payload in zip(log_times, sequences, payloads, strict=True):
                        add(channel, log_time, payload, log_time, seq)
                self.counts[name] += len(payloads)
            if self._yield_gil:
                time.sleep(0)  # let a waiting control thread have the GIL
        self._sequence[controller] = first + n
        t_last = data[CHANNEL_INDEX["t"], -1] if n else math.nan
        if math.isfinite(t_last):
            self._last_t[controller] = float(t_last)
        self.samples_written += n
        self.encode_seconds += time.perf_counter() - t0

    def _log_time(self, t: float) -> int:
        return self._start_ns + (round(t * 1e9) if math.isfinite(t) else 0)

    def _write_breath(self, controller: str, metrics: dict[str, float]) -> None:
        controller = _controller_name(controller)
        name = topic(controller, "breath")
        channel = self._channel(name, "hil.Breath")
        t = self._last_t.get(controller, 0.0)
        message = {"t": t, "controller": controller, **json_safe(metrics)}
        log_time = self._log_time(t)
        breath = metrics.get("breath", self.counts[name])
        seq = int(breath) if isinstance(breath, int | float) and math.isfinite(breath) else 0
        self._writer.add_message(channel, log_time, json.dumps(message).encode(), log_time, seq)
        self.counts[name] += 1

    def _write_event(self, event: RunEvent) -> None:
        log_time = self._log_time(event.t)
        message = {
            "t": json_safe(event.t),
            "kind": event.kind,
            "severity": event.severity,
            "message": event.message,
            "controller": event.controller,
            "detail": json_safe(event.detail),
        }
        channel = self._channel("/events", "hil.Event")
        self._writer.add_message(
            channel, log_time, json.dumps(message).encode(), log_time, self._event_seq
        )
        self.counts["/events"] += 1
        log = {
            "timestamp": {"sec": log_time // 1_000_000_000, "nsec": log_time % 1_000_000_000},
            "level": _LOG_LEVEL.get(event.severity, 2),
            "message": f"{event.kind}: {event.message}",
            "name": event.controller or "hil",
            "file": "",
            "line": 0,
        }
        channel = self._channel("/log", "foxglove.Log")
        self._writer.add_message(
            channel, log_time, json.dumps(log).encode(), log_time, self._event_seq
        )
        self.counts["/log"] += 1
        self._event_seq += 1

    def _report_drops(self) -> None:
        dropped = self._dropped_samples + self._dropped_items
        if dropped == self._reported_drops:
            return
        self._reported_drops = dropped
        t = max(self._last_t.values(), default=0.0)
        self._write_event(
            RunEvent(
                t=t,
                kind="record_dropped",
                severity="warning",
                message=(
                    f"recorder queue full: {self._dropped_items} items dropped so far, "
                    f"{self._dropped_samples} samples among them; the disk is slower than the run"
                ),
                detail={"items": self._dropped_items, "samples": self._dropped_samples},
            )
        )

    def _summary(self) -> dict[str, str]:
        rate = self.samples_written / self.encode_seconds if self.encode_seconds > 0 else math.nan
        return {
            "samples_written": str(self.samples_written),
            "dropped_items": str(self._dropped_items),
            "dropped_samples": str(self._dropped_samples),
            "encode_seconds": f"{self.encode_seconds:.3f}",
            "samples_per_second": f"{rate:.0f}",
            "message_counts": json.dumps(self.counts, sort_keys=True),
        }


def _controller_name(name: str) -> str:
    """Controller names become topic levels: keep them to [A-Za-z0-9_.-]."""
    if _CONTROLLER_NAME.match(name):
        return name
    cleaned = re.sub(r"[^A-Za-z0-9_.-]", "_", name)
    return cleaned or "controller"


# ================================================================================================
# Reading
# ================================================================================================


@dataclass
class RunRecording:
    """A recording read back by :func:`read_run`.

    Attributes
    ----------
    path
        The file read.
    samples
        ``samples[controller][channel]``: float64 arrays, one entry per sample, for every channel
        of :data:`hil.records.SAMPLE_CHANNELS` (NaN where not recorded, e.g. truth on hardware).
    breaths
        ``breaths[controller]``: per-breath metric dicts in breath order (None -> NaN).
    events
        The run's events in time order.
    metadata
        The metadata given to ``start`` (from ``metadata.json``), plus ``"recorder"`` (format
        version, start time, software versions) and ``"recording_summary"`` if the file is whole.
    attachments
        Attachment name -> bytes (``metadata.json``, the design, config files).
    message_counts
        Messages read per topic.
    truncated
        True if the file ends without a footer (a crash); ``damage`` says where and why.
    """

    path: Path
    samples: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)
    breaths: dict[str, list[dict[str, float]]] = field(default_factory=dict)
    events: list[RunEvent] = field(default_factory=list)
    metadata: dict[str, Any] = field(default_factory=dict)
    attachments: dict[str, bytes] = field(default_factory=dict)
    message_counts: dict[str, int] = field(default_factory=dict)
    truncated: bool = False
    damage: str = ""

    @property
    def controllers(self) -> list[str]:
        """Controllers in the order they were recorded."""
        return list(self.samples)

    def block(self, controller: str) -> SampleBlock:
        """The controller's samples as one :class:`SampleBlock` (``SAMPLE_CHANNELS`` rows)."""
        columns = self.samples[controller]
        return SampleBlock(controller, np.vstack([columns[name] for name in SAMPLE_CHANNELS]))

    def design_plots(self) -> dict[str, Any] | None:
        """The design's plot data (see :func:`design_plots_json`), or None if not recorded."""
        raw = self.attachments.get(DESIGN_PLOTS_ATTACHMENT)
        if raw is None:
            return None
        try:
            return parse_design_plots(json.loads(raw))
        except (ValueError, KeyError, TypeError) as exc:
            raise ConfigError(
                f"attachment {DESIGN_PLOTS_ATTACHMENT} is not valid design plot data: {exc}",
                where=str(self.path),
            ) from None


class _SampleAccumulator:
    """Collects one controller's sample messages and decodes them per topic in one go.

    Messages are placed by their sequence (the sample index), so topics line up even where a
    truncated file lost the last messages of some topics, or drops left gaps (NaN there).
    """

    def __init__(self):
        self.sequences: dict[str, list[int]] = {kind: [] for kind in SAMPLE_TOPICS}
        self.payloads: dict[str, list[bytes]] = {kind: [] for kind in SAMPLE_TOPICS}

    def add(self, kind: str, sequence: int, data: bytes) -> None:
        self.sequences[kind].append(sequence)
        self.payloads[kind].append(data)

    def arrays(self) -> dict[str, np.ndarray]:
        # The pressure topic defines the samples.
        pressure = self.sequences["pressure"]
        n = max(pressure) + 1 if pressure else 0
        out = {name: np.full(n, np.nan) for name in SAMPLE_CHANNELS}
        for kind, fields in SAMPLE_TOPICS.items():
            if not self.payloads[kind]:
                continue
            # One json.loads for the whole topic: the C decoder instead of a call per message.
            messages = json.loads(b"[" + b",".join(self.payloads[kind]) + b"]")
            idx = np.asarray(self.sequences[kind], dtype=np.int64)
            keep = idx < n
            for name in fields:
                values = [m.get(name) for m in messages]
                try:
                    column = np.array(values, dtype=float)
                except TypeError:  # None (null) or a missing field
                    column = np.array([math.nan if v is None else v for v in values], dtype=float)
                out[name][idx[keep]] = column[keep]
        return out


def _chunk_records(chunk) -> list:
    """The records of a chunk: message records parsed directly (mcap's record-by-record stream
    reader costs ~10 us a message), anything else by the mcap library."""
    from mcap.records import Message
    from mcap.stream_reader import breakup_chunk

    if chunk.compression == "zstd":
        import zstandard

        data = zstandard.ZstdDecompressor().decompress(chunk.data, chunk.uncompressed_size)
    elif chunk.compression == "lz4":
        import lz4.frame

        data = lz4.frame.decompress(chunk.data)
    elif chunk.compression == "":
        data = chunk.data
    else:
        return breakup_chunk(chunk, validate_crc=True)  # let mcap say what it cannot read
    if chunk.uncompressed_crc and zlib.crc32(data) != chunk.uncompressed_crc:
        raise ValueError("chunk CRC mismatch")
    records = []
    pos, end = 0, len(data)
    unpack = struct.unpack_from
    while pos < end:
        op, length = unpack("<BQ", data, pos)
        body = pos + 9
        if body + length > end:
            raise ValueError("record runs past the end of its chunk")
        if op == _OP_MESSAGE:
            channel_id, sequence, log_time, publish_time = unpack("<HIQQ", data, body)
            records.append(
                Message(
                    channel_id=channel_id, sequence=sequence, log_time=log_time,
                    publish_time=publish_time, data=data[body + 22 : body + length],
                )
            )  # fmt: skip
        else:
            single = type(chunk)(
                compression="", data=data[pos : body + length], message_start_time=0,
                message_end_time=0, uncompressed_crc=0, uncompressed_size=length + 9,
            )  # fmt: skip
            records += breakup_chunk(single, validate_crc=False)
        pos = body + length
    return records


_MCAP_MAGIC = b"\x89MCAP0\r\n"


def _iter_records(fh, size: int):
    """The top-level records of an MCAP file, parsed with mcap.records; index records (which
    the reader does not need, and which mcap parses entry by entry) are skipped unread.

    Raises EOFError / ValueError / struct.error where the file is cut or damaged.
    """
    from io import BytesIO

    from mcap.data_stream import ReadDataStream
    from mcap.opcode import Opcode
    from mcap.records import (
        Attachment,
        Channel,
        Chunk,
        DataEnd,
        Footer,
        Header,
        Message,
        Metadata,
        Schema,
    )

    parsers = {
        Opcode.HEADER: Header, Opcode.FOOTER: Footer, Opcode.SCHEMA: Schema,
        Opcode.CHANNEL: Channel, Opcode.CHUNK: Chunk, Opcode.ATTACHMENT: Attachment,
        Opcode.METADATA: Metadata, Opcode.DATA_END: DataEnd,
    }  # fmt: skip
    magic = fh.read(len(_MCAP_MAGIC))
    if magic != _MCAP_MAGIC:
        raise ValueError(f"no MCAP magic at the start (found {magic[:8]!r})")
    while True:
        head = fh.read(9)
        if not head:
            return
        if len(head) < 9:
            raise EOFError("a record header cut short")
        op, length = struct.unpack("<BQ", head)
        if length > size:
            raise ValueError(f"a record of {length} bytes in a file of {size}")
        parser = parsers.get(op)
        if parser is None and op != Opcode.MESSAGE:
            fh.seek(length, 1)
            continue
        body = fh.read(length)
        if len(body) < length:
            raise EOFError(f"a record cut short ({len(body)} of {length} bytes)")
        stream = ReadDataStream(BytesIO(body))
        record = Message.read(stream, length) if op == Opcode.MESSAGE else parser.read(stream)
        yield record
        if op == Opcode.FOOTER:
            return


def read_run(path: str | Path) -> RunRecording:
    """Read a recording written by :class:`McapRecorder`, complete or truncated by a crash.

    A file without footer (the writer was killed) is read up to its last whole record; a partial
    last chunk is skipped. ``truncated`` and ``damage`` on the result say so.

    Raises
    ------
    ConfigError
        If the file does not exist, is not MCAP, or is damaged before its first record.
    """
    from mcap.exceptions import McapError
    from mcap.records import Attachment, Channel, Chunk, Footer, Message, Metadata

    path = Path(path)
    try:
        size = path.stat().st_size
        fh = open(path, "rb")
    except FileNotFoundError:
        raise ConfigError("no such recording", where=str(path), accepted="an .mcap file") from None
    except OSError as exc:
        raise ConfigError(f"cannot read the recording: {exc.strerror}", where=str(path)) from None
    result = RunRecording(path=path)
    channels: dict[int, str] = {}
    accumulators: dict[str, _SampleAccumulator] = {}
    breaths: dict[str, list[tuple[int, dict]]] = {}
    events: list[tuple[int, RunEvent]] = []
    records_metadata: dict[str, dict[str, str]] = {}
    footer_seen = False
    records_read = 0
    topic_parts: dict[str, list[str]] = {}

    def handle(record) -> None:
        if isinstance(record, Channel):
            channels[record.id] = record.topic
        elif isinstance(record, Message):
            name = channels.get(record.channel_id)
            if name is None:
                return
            result.message_counts[name] = result.message_counts.get(name, 0) + 1
            parts = topic_parts.get(name)
            if parts is None:
                parts = topic_parts[name] = name.strip("/").split("/")
            if len(parts) == 2 and parts[1] in SAMPLE_TOPICS:
                acc = accumulators.get(parts[0])
                if acc is None:
                    acc = accumulators[parts[0]] = _SampleAccumulator()
                acc.add(parts[1], record.sequence, record.data)
            elif len(parts) == 2 and parts[1] == "breath":
                metrics = json.loads(record.data)
                metrics.pop("controller", None)
                metrics.pop("t", None)
                clean = {k: math.nan if v is None else v for k, v in metrics.items()}
                breaths.setdefault(parts[0], []).append((record.sequence, clean))
            elif name == "/events":
                ev = json.loads(record.data)
                event = RunEvent(
                    t=math.nan if ev.get("t") is None else float(ev["t"]),
                    kind=ev.get("kind", ""),
                    severity=ev.get("severity", "info"),
                    message=ev.get("message", ""),
                    controller=ev.get("controller", ""),
                    detail=ev.get("detail") or {},
                )
                events.append((record.log_time, event))
        elif isinstance(record, Attachment):
            result.attachments[record.name] = bytes(record.data)
        elif isinstance(record, Metadata):
            records_metadata[record.name] = dict(record.metadata)

    with fh:
        records = _iter_records(fh, size)
        while True:
            try:
                record = next(records)
            except StopIteration:
                break
            except (McapError, struct.error, ValueError, EOFError, MemoryError) as exc:
                if records_read == 0:
                    raise ConfigError(
                        f"not an MCAP recording ({_describe(exc)})",
                        where=str(path),
                        accepted="an .mcap file written by hil",
                    ) from None
                result.truncated = True
                result.damage = f"ends without a footer after byte {fh.tell()}: {_describe(exc)}"
                break
            records_read += 1
            if isinstance(record, Footer):
                footer_seen = True
                break
            if isinstance(record, Chunk):
                try:
                    inner = _chunk_records(record)
                except Exception as exc:  # a torn or corrupt chunk: keep what came before
                    result.truncated = True
                    result.damage = f"a damaged chunk at the end: {_describe(exc)}"
                    break
                for r in inner:
                    handle(r)
            else:
                handle(record)
    if not footer_seen and not result.truncated:
        result.truncated = True
        result.damage = "ends without a footer (the writer did not close it)"
    if records_read == 0:
        raise ConfigError(
            "empty recording", where=str(path), accepted="an .mcap file written by hil"
        )

    for controller, acc in accumulators.items():
        result.samples[controller] = acc.arrays()
    for controller, items in breaths.items():
        result.breaths[controller] = [m for _, m in sorted(items, key=lambda x: x[0])]
    result.events = [e for _, e in sorted(events, key=lambda x: x[0])]
    if METADATA_ATTACHMENT in result.attachments:
        try:
            result.metadata = json.loads(result.attachments[METADATA_ATTACHMENT])
        except ValueError:
            result.metadata = {}
    else:
        result.metadata = {k: v for k, v in records_metadata.items() if k != "recorder"}
    for name in ("recorder", "recording_summary"):
        if name in records_metadata:
            result.metadata[name] = records_metadata[name]
    return result


def _describe(exc: BaseException) -> str:
    text = str(exc)
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


# ================================================================================================
# Design plot data (FRFs, fit, stability) -- what hil view and hil report draw from a design
# ================================================================================================


def _complex_to_json(values: Any) -> dict[str, list]:
    arr = np.asarray(values, dtype=complex)
    return {"re": json_safe(arr.real), "im": json_safe(arr.imag)}


def _complex_from_json(obj: Any) -> np.ndarray:
    if isinstance(obj, Mapping):
        return np.asarray(obj["re"], dtype=float) + 1j * np.asarray(obj["im"], dtype=float)
    return np.asarray(obj, dtype=complex)


def design_plots_json(plots: Mapping[str, Any]) -> bytes:
    """Serialise the design's plot data for the :data:`DESIGN_PLOTS_ATTACHMENT` attachment.

    Parameters
    ----------
    plots
        A plain dict (so this does not depend on the design class)::

            {
              "frfs": [{"name": str, "freq_hz": (m,), "response": complex (m,)}, ...],
              "fit": {"freq_hz": (m,), "response": complex (m,)},         # optional
              "stability": [                                              # optional
                  {"name": str, "freq_hz": (m,),
                   "without_q": |1 - T_i L| (m,), "with_q": |Q (1 - T_i L)| (m,)}, ...],
              "q_cutoff_hz": float, "margin": float, "name": str          # optional
            }

        FRF responses are of T (target to measured pressure), Ts = 2 ms.
    """
    out: dict[str, Any] = {"version": 1}
    out["frfs"] = [
        {
            "name": str(f.get("name", f"FRF {i + 1}")),
            "freq_hz": json_safe(np.asarray(f["freq_hz"], dtype=float)),
            "response": _complex_to_json(f["response"]),
            **(
                {"variance": json_safe(np.asarray(f["variance"], dtype=float))}
                if f.get("variance") is not None
                else {}
            ),
        }
        for i, f in enumerate(plots.get("frfs", []))
    ]
    if plots.get("fit") is not None:
        fit = plots["fit"]
        out["fit"] = {
            "name": str(fit.get("name", "fit")),
            "freq_hz": json_safe(np.asarray(fit["freq_hz"], dtype=float)),
            "response": _complex_to_json(fit["response"]),
        }
    out["stability"] = [
        {
            "name": str(s.get("name", f"FRF {i + 1}")),
            "freq_hz": json_safe(np.asarray(s["freq_hz"], dtype=float)),
            "without_q": json_safe(np.abs(np.asarray(s["without_q"]))),
            "with_q": json_safe(np.abs(np.asarray(s["with_q"]))),
        }
        for i, s in enumerate(plots.get("stability", []))
    ]
    for key in ("q_cutoff_hz", "margin", "name"):
        if key in plots:
            out[key] = json_safe(plots[key])
    return json.dumps(out).encode()


def parse_design_plots(obj: Mapping[str, Any]) -> dict[str, Any]:
    """The inverse of :func:`design_plots_json`: numpy arrays (complex responses) again."""

    def floats(v):
        return np.asarray([math.nan if x is None else x for x in v], dtype=float)

    out: dict[str, Any] = {
        "frfs": [
            {
                "name": f["name"],
                "freq_hz": floats(f["freq_hz"]),
                "response": _complex_from_json(f["response"]),
                **({"variance": floats(f["variance"])} if "variance" in f else {}),
            }
            for f in obj.get("frfs", [])
        ],
        "stability": [
            {
                "name": s["name"],
                "freq_hz": floats(s["freq_hz"]),
                "without_q": floats(s["without_q"]),
                "with_q": floats(s["with_q"]),
            }
            for s in obj.get("stability", [])
        ],
    }
    if obj.get("fit") is not None:
        fit = obj["fit"]
        out["fit"] = {
            "name": fit.get("name", "fit"),
            "freq_hz": floats(fit["freq_hz"]),
            "response": _complex_from_json(fit["response"]),
        }
    for key in ("q_cutoff_hz", "margin", "name"):
        if key in obj:
            out[key] = obj[key]
    return out
