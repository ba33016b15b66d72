import os

# Tiny networks: one thread per process is faster, and tests may run beside other jobs.
os.environ.setdefault("OMP_NUM_THREADS", "1")
