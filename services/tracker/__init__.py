"""covfleet tracker service.

OpenCV's thread pool (the pthreads backend of the PyPI wheels) keeps each worker spinning for
2000 iterations after its share of a parallel region: about 1 ms of a core after every
detection, exactly while the frame's poses travel to the router and the bridges. Told before
OpenCV loads (it reads the setting once, when its library is loaded), the workers sleep at
once instead. An operator's own value in the environment wins. OpenCV built with another
backend (Debian's, TBB) ignores the variable.
"""
import os

os.environ.setdefault("OPENCV_THREAD_POOL_ACTIVE_WAIT_WORKER", "0")
