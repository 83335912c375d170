"""The functional core: pure physics and derivation, no threads, files or sockets (docs/architecture.md)."""
