"""The coverage core: pure, typed maths of the chapter (floor frame, metres, radians, seconds)."""
