"""covfleet's shared library: the pure coverage maths (common.coverage), the wire models
(common.wire), the files a user writes (common.files), the bus (common.bus) and the run file
(common.runs). Only bus.py opens sockets and only runs.py writes files; the maths does no I/O."""
