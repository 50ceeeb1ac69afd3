"""The `softarm` command: one module per subcommand group (app/cli/command.py parses).

The CLI reaches the server only to serve (app/cli/serve.py)."""

from app.cli.command import main

__all__ = ["main"]
