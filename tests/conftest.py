"""Suite-wide settings: one torch thread per test process.

With ``pytest -n 2`` on two cores, torch's default intra-op pool oversubscribes the
machine and tiny kernels slow down a thousandfold; one thread keeps the suite fast and
its floating-point reductions identical from run to run.
"""

import torch

torch.set_num_threads(1)
