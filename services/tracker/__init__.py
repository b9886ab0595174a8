"""covfleet tracker service.

OpenCV's thread pool (the pthreads backend of the PyPI wheels) keeps each worker spinning for
2000 iterations after its share of a parallel region: about 1 ms of a core after every
detection, exactly while the frame's poses travel to the router and the bridges. 200 still
bridges the short gaps between one detection's regions (at 0 every region woke a sleeping
worker, and detection took longer) and spins about 0.1 ms after the last. It must be set
before OpenCV loads (OpenCV reads it once, when its library is loaded); an operator's own
value in the environment wins. OpenCV built with another backend (Debian's, TBB) ignores it.
"""
import os

os.environ.setdefault("OPENCV_THREAD_POOL_ACTIVE_WAIT_WORKER", "200")
