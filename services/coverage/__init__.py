"""`covfleet evaluate | simulate | studies`: the coverage core run in-process."""
