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
                               p_lung, q_patient, volume, q_leak, p_out, p_mus,
                               effort_onset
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
No recording is lost (:mod:`hil.recording.files`): an existing file is refused unless
``overwrite``; default names carry the millisecond and the process id; the file is written as
``out.partial.mcap`` and renamed to ``out.mcap`` once complete, so a run killed outright leaves
``out.partial.mcap``, which :func:`read_run` reads (given either name).

The package: :mod:`~hil.recording.schema` (topics, JSON Schemas, encoding, design plot data),
:mod:`~hil.recording.mcap_writer` (the batch MCAP writer), :mod:`~hil.recording.sink` (the queued
sink base shared with the Rerun sink), :mod:`~hil.recording.files` (exclusive create, partial
names, rename), :mod:`~hil.recording.recorder` (:class:`McapRecorder`) and
:mod:`~hil.recording.reader` (:func:`read_run`).
"""

from hil.recording.files import (
    check_new_file,
    default_recording_path,
    find_partial,
    is_partial,
    partial_path,
    same_file,
)
from hil.recording.mcap_writer import BatchMcapWriter
from hil.recording.reader import RunRecording, read_run
from hil.recording.recorder import McapRecorder, software_versions
from hil.recording.schema import (
    BLOWER_FIELDS,
    DESIGN_PLOTS_ATTACHMENT,
    MCAP_PROFILE,
    METADATA_ATTACHMENT,
    PRESSURE_FIELDS,
    RECORDING_FORMAT_VERSION,
    SAMPLE_TOPICS,
    SCHEMAS,
    TIMING_FIELDS,
    TRUTH_FIELDS,
    design_plots_json,
    encode_sample_messages,
    parse_design_plots,
    sample_templates,
    topic,
)
from hil.recording.sink import Mailbox, QueuedSink, lower_thread_priority

__all__ = [
    "BLOWER_FIELDS",
    "DESIGN_PLOTS_ATTACHMENT",
    "MCAP_PROFILE",
    "METADATA_ATTACHMENT",
    "PRESSURE_FIELDS",
    "RECORDING_FORMAT_VERSION",
    "SAMPLE_TOPICS",
    "SCHEMAS",
    "TIMING_FIELDS",
    "TRUTH_FIELDS",
    "BatchMcapWriter",
    "Mailbox",
    "McapRecorder",
    "QueuedSink",
    "RunRecording",
    "check_new_file",
    "default_recording_path",
    "design_plots_json",
    "encode_sample_messages",
    "find_partial",
    "is_partial",
    "lower_thread_priority",
    "parse_design_plots",
    "partial_path",
    "read_run",
    "same_file",
    "sample_templates",
    "software_versions",
    "topic",
]
