"""covfleet tracker service."""
