"""covfleet robot_bridge service."""
