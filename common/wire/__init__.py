"""What goes over the bus: one pydantic model per message, and the key-expression layout."""
