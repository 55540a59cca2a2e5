"""The node runtime: the shell around a pure node object, time-triggered on the scheduled bus.

A node (:class:`rig.node.Node`) has no clock, socket or sleep. Its runtime gives it both. The
runtime is a package of rooms, each readable and testable alone with time as an input:

- :mod:`rig.runtime.shell`: :class:`NodeShell`, the facade: frames in with
  :meth:`NodeShell.on_frame` (their bus timestamps), :meth:`NodeShell.run` performs everything
  due at ``now`` (steps, Tx triggers, REF, takeover) and returns the frames to send, and
  :meth:`NodeShell.next_event` says when to call it again. It owns the step timing. The lockstep
  harness (:mod:`rig.lockstep`) drives the same shell in simulated time.
- :mod:`rig.runtime.cycle`: REF, cycle alignment and integration, time masters (takeover,
  handover, yield), membership.
- :mod:`rig.runtime.tx`: message buffers, the local bus guardian, Tx triggers (lost slots are
  dropped, never sent late), arbitrating windows for event messages.
- :mod:`rig.runtime.faults`: the runtime's own node faults (``silence``, ``babble``,
  ``slot_slip``; codes and duty cycle from :mod:`rig.faults`), inserted by authenticated
  TEST_CMD frames whose TARGET is this node's id; ``kill`` and ``stop`` are the supervisor's.
- :mod:`rig.runtime.metrics`: counters and timing windows, the content of the metrics file.
- :mod:`rig.runtime.frames`: :class:`Out` and the named records that travel between rooms.
- :mod:`rig.runtime.realtime`: :class:`RealTimeRunner` drives a shell on the machine clock;
  :mod:`rig.runtime.osrt`: SCHED_FIFO, timer slack, CPU latency request.
- :mod:`rig.runtime.entry`: :func:`main`, the process entry point, ``python -m rig.runtime
  --config PATH --name RIG --node NODE``; :mod:`rig.runtime.tools`: helpers for tools that are
  not nodes.

A node and its runtime talk only through ``step``, ``status`` and the ``rt_metrics`` hook of the
node protocol (:class:`rig.node.Node`).
"""

from rig.faults import RUNTIME_FAULTS
from rig.runtime.entry import LOG_FORMAT, main
from rig.runtime.faults import BABBLE_BACKOFF_FRAMES, BABBLE_BURST_MAX, BABBLE_TICK_S, ActiveFault, NodeFaults
from rig.runtime.frames import Out
from rig.runtime.metrics import LOST_RECENT_MAX, ShellMetrics
from rig.runtime.osrt import CPU_LATENCY_DEVICE, request_cpu_latency, set_realtime, set_timer_slack
from rig.runtime.realtime import BOOST_AHEAD_S, MIN_SLEEP_S, REF_READ_AHEAD_S, RealTimeRunner
from rig.runtime.shell import INPUT_QUEUE_MAX, LATE_FRACTION, NodeShell
from rig.runtime.tools import send_in_arbitrating_window
from rig.runtime.tx import EVENT_QUEUE_MAX

__all__ = ["ActiveFault", "NodeShell", "Out", "RUNTIME_FAULTS", "RealTimeRunner", "main", "request_cpu_latency",
           "send_in_arbitrating_window", "set_realtime", "set_timer_slack",
           "BABBLE_BACKOFF_FRAMES", "BABBLE_BURST_MAX", "BABBLE_TICK_S", "BOOST_AHEAD_S", "CPU_LATENCY_DEVICE",
           "EVENT_QUEUE_MAX", "INPUT_QUEUE_MAX", "LATE_FRACTION", "LOG_FORMAT", "LOST_RECENT_MAX", "MIN_SLEEP_S",
           "NodeFaults", "REF_READ_AHEAD_S", "ShellMetrics"]
