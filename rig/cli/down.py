"""``rig down [--name RIG]``: stop a rig and remove its run-time files.

The supervisor gets SIGTERM: it stops every node with SIGINT, then SIGKILL after ``grace_s``,
then the brokers, and removes its socket, state and pid files. ``rig down`` waits for that and
then checks that no process, socket or pid file of the rig is left; if the supervisor hangs (or
was killed earlier and left processes behind) it finishes the job itself. Logs and the last
metrics stay for post-mortem reading (``rig logs``). A rig that is not up: one line, exit 2.

A supervisor killed earlier may have left the kernel's RT throttling off (:mod:`rig.rtthrottle`):
with no other rig holding it off, ``rig down`` writes back the value the first rig found.
"""

from __future__ import annotations

from rig import rigctl


def add_subparser(sub) -> None:
    p = sub.add_parser("down", help="stop the rig: every node, then the brokers; remove sockets and pid files")
    p.add_argument("--name", help="rig name (default: $RIG_NAME, else [rig].name, else 'default')")
    p.add_argument("--config", help="configuration file, for its [rig] table (name, run_root)")
    p.set_defaults(func=run_down)


def _tidy_rt_throttling() -> None:
    from rig.rtthrottle import RtThrottling

    try:
        v = RtThrottling().tidy()
    except (OSError, ValueError):
        return
    if v is not None:
        print(f"kernel RT throttling restored: sched_rt_runtime_us = {v} (no rig holds it off)")


def run_down(args) -> int:
    try:
        return _run_down(args)
    finally:
        _tidy_rt_throttling()


def _run_down(args) -> int:
    s = rigctl.down(args.name, config=args.config)
    if not s.supervisor:
        print(f'rig "{s.rig}": no supervisor; stopped {len(s.stale)} stale process(es), removed {", ".join(s.files) or "no files"}')
        return 0
    extra = " (supervisor did not stop in time: killed it)" if s.forced else ""
    print(f'rig "{s.rig}" down: {s.processes} process(es) stopped{extra}')
    return 0
