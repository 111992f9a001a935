"""``python -m models.train`` for torchrun, where each rank but 0 gets ``--out OUT.rankK``:
as if every machine of a multi-node run had a folder of its own (the gloo test in
test_models_train.py)."""

import os
import sys

from models.train import main

if __name__ == "__main__":
    rank = int(os.environ.get("RANK", "0"))
    argv = sys.argv[1:]
    if rank:
        at = argv.index("--out") + 1
        argv[at] = f"{argv[at]}.rank{rank}"
    sys.argv = [sys.argv[0], *argv]
    main()
