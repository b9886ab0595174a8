"""Whether a received message can be trusted: its stamps judged by the receiver's clock, the
senders' clock offsets, rates and byte budgets, and the one pose intake (pure, no I/O)."""
