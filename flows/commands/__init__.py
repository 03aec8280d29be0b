"""The handlers of the `harvest` commands, one module per kind of work; `flows/cli_parser.py` maps
each command to its handler and `flows/cli.py` runs it."""
