"""The engine's own ``rig`` subcommands (``cmd``, ``demo``, ``design``, ``sim``).

Each module exports ``add_subparser(subparsers)``, as those of :mod:`rig.cli` do; ``rig`` finds
them through the entry point group ``rig.cli`` (:func:`rig.profile.cli_modules`).
"""
