"""One module per `roughlog` sub-command (see edge/cli.py)."""
