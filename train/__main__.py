"""``python -m mapkit.train ARGS`` is ``mapkit train ARGS``: the entry point for ``torchrun``.

Example (two processes on this machine, gloo on CPU, NCCL on GPUs)::

    torchrun --nproc_per_node 2 -m mapkit.train data/apartment -o model.pt --time-budget-min 15
"""

from __future__ import annotations

import sys

from mapkit.cli import main

if __name__ == "__main__":
    sys.exit(main(["train", *sys.argv[1:]]))
