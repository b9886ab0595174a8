"""covfleet planner service."""
