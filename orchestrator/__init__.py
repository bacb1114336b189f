"""Orchestrator: scenario files, the fmpy co-simulation master, metrics, plots and the command line.

Importing it limits the BLAS/OpenMP thread pools of this process and of the processes it starts
(report and sweep workers, other FMI hosts) to one thread, unless the environment already says
otherwise: every matrix here is at most 25x25, where extra BLAS threads only add latency (measured:
one 5x5 DARE 0.75 ms with one thread, 46 ms with two on a busy 2-core machine).  It must come
before NumPy is imported to take effect, which the ``formation`` command guarantees.
"""
import os as _os

for _name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    _os.environ.setdefault(_name, "1")
