"""The CLI's subcommands, one module per group of verbs (imported lazily by cli.py)."""
