"""covfleet's pure core: geometry, coverage cells, control laws, metrics, and the
models of files and messages. Nothing in here opens a socket, a serial port or a camera."""
