"""covfleet recorder service."""
