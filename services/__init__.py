"""covfleet's processes: thin loops around common/ that talk over Zenoh, serial ports and cameras."""
