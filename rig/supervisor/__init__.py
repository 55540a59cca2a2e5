"""Start, watch, restart and stop the processes of one rig.

The supervisor is one process per rig (``python -m rig.supervisor``, started by ``rig up``). It
owns every process of the registry (:mod:`rig.processes`): brokers first, then the nodes, each
``python -m rig.runtime --config PATH --name RIG --node NODE`` with stdout and stderr appended to
``RUN_DIR/logs/NODE.log``.

Watching
    A process that exits without being asked to is restarted after
    ``[supervisor].restart_backoff_s[k]`` seconds (``k`` = restarts within ``restart_window_s``,
    the last delay repeats); after ``max_restarts`` in the window it is marked ``failed``. A node
    that exits with code 2 (a configuration error) before it ever ran is ``failed`` at once.
    The watchdog restarts a node whose heartbeat, the mtime of ``RUN_DIR/metrics/NODE.json``, is
    older than ``watchdog_s`` (a node that has not written one ``up_timeout_s`` after its start
    counts as hung too). A node with ``standby = true`` has a warm standby (:mod:`rig.standby`),
    started once the rig is up and again after each takeover: a death, a hang or a restart
    request hands the node over to it at once, without the backoff.

Files in the run directory
    ``supervisor.pid``  the supervisor's pid, locked with ``flock`` for as long as it runs (the
                        lock, not the file, says the rig is up);
    ``supervisor.sock`` the control socket (mode 0600), see :mod:`rig.control`;
    ``supervisor.json`` its state, rewritten atomically on every change and at 2 Hz;
    ``logs/NAME.log``   per process (the previous run's as ``NAME.log.1``).
    All but the logs and the last metrics are removed when the supervisor exits.

Stopping
    SIGTERM or SIGINT (or the ``down`` request) stops every node with SIGINT, then SIGKILL after
    ``grace_s``; then the brokers the same way; then the supervisor removes its files and exits.
    With an owner (``--owner PID``, :mod:`rig.owner`), the owner's death, by any signal, stops
    the rig the same way; without one the rig runs until it is stopped.

Control protocol
    One JSON object per connection on ``supervisor.sock``, one JSON reply, e.g.
    ``{"cmd": "signal", "node": "act_a8", "signal": "STOP"}`` -> ``{"ok": true, ...}``.
    Requests: ``ping``, ``status``, ``down``, ``restart``, ``stop``, ``start``, ``signal``
    (``STOP`` and ``CONT`` suspend and resume a node without the watchdog or the restart logic
    taking it for dead; any other signal is delivered as is, so ``KILL`` is a node death that the
    supervisor detects and restarts). :class:`rig.control.Control` is the client.

Rooms
    :mod:`rig.supervisor.core` (:class:`Supervisor`), :mod:`rig.supervisor.daemon` (the process:
    arguments, logging, its own priority; ``python -m rig.supervisor`` runs its ``main``),
    :mod:`rig.proctable` (one process, the restart policy), :mod:`rig.standby` (the warm
    standbys), :mod:`rig.readiness` (membership
    and the ``rig up`` report), :mod:`rig.control` (the control socket), :mod:`rig.rundir` (the
    run directory's files), :mod:`rig.rigctl` (up / down / status / control for callers).
"""

from rig.control import Control
from rig.proctable import CONFIG_ERROR_EXIT, Proc, parse_signal, signal_name
from rig.readiness import MEMBER_WINDOW_S
from rig.rundir import (
    PID_FILE,
    SOCK_FILE,
    STATE_FILE,
    SUPERVISOR_LOG,
    AlreadyUp,
    NotUp,
    last_log_line,
    not_up_message,
    pid_alive,
    read_json,
    supervisor_pid,
    write_json_atomic,
)
from rig.supervisor.core import STATES, Supervisor, collect_status, locate
from rig.supervisor.daemon import main, own_priority, setup_logging

# Names that other rooms import from here (rig.inject, rig.bench, rig.cli.fault, rig.cli._buses,
# tests); their homes are rig.rundir, rig.control, rig.proctable, rig.readiness and this
# package's core and daemon.
__all__ = [
    "AlreadyUp", "CONFIG_ERROR_EXIT", "Control", "MEMBER_WINDOW_S", "NotUp", "PID_FILE", "Proc",
    "SOCK_FILE", "STATES", "STATE_FILE", "SUPERVISOR_LOG", "Supervisor", "collect_status",
    "last_log_line", "locate", "main", "not_up_message", "own_priority", "parse_signal", "pid_alive",
    "read_json", "setup_logging", "signal_name", "supervisor_pid", "write_json_atomic",
]
