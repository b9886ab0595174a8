"""The files a user writes: lab file, scenario file, and the specs they share (pydantic)."""
