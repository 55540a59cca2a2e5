"""``python -m rig.runtime --config PATH --name RIG --node NODE`` (see :func:`rig.runtime.main`)."""

import sys

from rig.runtime.entry import main

sys.exit(main())
