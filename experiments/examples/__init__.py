"""Examples that use optional extras (not part of the tests)."""
