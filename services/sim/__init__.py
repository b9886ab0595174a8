"""covfleet sim service."""
