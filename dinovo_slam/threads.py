"""How many threads each process's numeric libraries may use.

On a machine with few cores the frontend process and the map worker process each get a share, and every
library with a thread pool of its own must keep to it: torch, OpenCV, and the BLAS behind numpy and scipy
(OpenBLAS starts one thread per core and its idle threads spin). Measured on the 4,500-frame tour (2 cores):
the map worker's second OpenBLAS thread used half a core, in sgemm, beside the frontend.
"""
from __future__ import annotations

import sys


def limit_threads(n: int) -> None:
    """At most `n` threads in torch (if imported), OpenCV and the BLAS libraries loaded so far; 0: leave
    them as they are."""
    if n <= 0:
        return
    import cv2
    from threadpoolctl import threadpool_limits

    cv2.setNumThreads(n)
    threadpool_limits(limits=n)  # not as a context: it holds for the rest of the process
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.set_num_threads(n)
