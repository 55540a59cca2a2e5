"""``rig trace``'s library: who held the CPUs when a slot was lost.

- :mod:`rig.trace.tracefs`: a tracefs instance of its own (set up, read back, removed);
- :mod:`rig.trace.probe`: the host probes (one per CPU, SCHED_FIFO 99, late wake-ups marked);
- :mod:`rig.trace.record`: :func:`~rig.trace.record.record` a running rig (what the CLI calls);
- :mod:`rig.trace.parse`: the kernel's trace text into events;
- :mod:`rig.trace.timeline`: the recording on the trace's clock (CPU slices, thread states,
  the nodes' events, probe stalls);
- :mod:`rig.trace.explain`: each lost slot and late step, its occupants and cause;
- :mod:`rig.trace.chrome`: the Chrome Trace Event Format (Perfetto);
- :mod:`rig.trace.figure`: one basic cycle as a PNG.
"""
