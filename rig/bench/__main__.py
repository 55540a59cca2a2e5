"""``python -m rig.bench --monitor CONFIG RIG OUT`` (the monitor process), or the benchmark with
the arguments of ``rig bench``."""

from __future__ import annotations

import signal
import sys


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["--monitor"]:
        if len(argv) != 4:
            print("error: python -m rig.bench --monitor CONFIG RIG OUT", file=sys.stderr)
            return 2
        from rig.bench.latency import monitor

        signal.signal(signal.SIGINT, signal.SIG_IGN)  # the bench stops it through stdin
        return monitor(argv[1], argv[2], argv[3])
    from rig.cli.main import main as cli

    return cli(["bench", *argv])


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
