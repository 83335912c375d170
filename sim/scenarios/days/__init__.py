"""Built-in service-day scenarios (TOML), loaded by name with sim.day.load_day."""
