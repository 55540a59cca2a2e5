"""The `rig` command: one module per subcommand, each exporting ``add_subparser(subparsers)``."""
