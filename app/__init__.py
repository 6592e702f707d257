"""sphere-dp service: serves the solver's tables over HTTP (SPEC §5)."""
