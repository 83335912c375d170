"""Built-in scenario files (TOML), loaded by name with sim.scenario.load_scenario."""
