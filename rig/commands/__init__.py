"""One module per `rig` subcommand; each defines add_arguments(parser) and run(args) -> int."""
