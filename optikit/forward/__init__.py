"""Forward-facing validation simulator."""
