"""The virtual rig: the plant served over the real wire protocols (blower on CAN, sensor on a
serial line), embedded in the host process or standalone (``hil bench serve``).

Reuses the drivers' codecs, never their I/O classes.
"""

from virtual_bench.rig.devices import BlowerNode, BlowerNodeParams, SensorFaults, SensorStream
from virtual_bench.rig.embedded import EmbeddedRig
from virtual_bench.rig.rig import CLOCKS, RigStats, VirtualRig, open_pty_pair

__all__ = [
    "CLOCKS",
    "BlowerNode",
    "BlowerNodeParams",
    "EmbeddedRig",
    "RigStats",
    "SensorFaults",
    "SensorStream",
    "VirtualRig",
    "open_pty_pair",
]
