"""covfleet lab service."""
