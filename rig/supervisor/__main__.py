"""``python -m rig.supervisor --config PATH --name RIG ...``: :func:`rig.supervisor.daemon.main`."""

import sys

from rig.supervisor.daemon import main

if __name__ == "__main__":
    sys.exit(main())
