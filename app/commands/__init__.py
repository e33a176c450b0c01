"""Subcommands of the `bevpf` CLI (see `app.cli`)."""
