"""CLI subcommands. Each module here defines `register(subparsers)` and adds one or more subcommands,
each with `set_defaults(func=run)` where `run(args) -> int | None`. dmf.cli discovers them."""
