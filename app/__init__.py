"""sphere-dp service: serves the solver's tables over HTTP (docs/http-api.md)."""
