"""Feature matcher: query frames against the taught reference model (README.md)."""
