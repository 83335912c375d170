"""The vehicle service: the daemon, its configuration, storage, status and systemd glue (docs/architecture.md)."""
