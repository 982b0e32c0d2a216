"""The paper reproduced: ``columba paper`` as a script (see :mod:`columba.gcs.paper`).

    python benchmarks/paper.py --out paper-out [--seeds 5] [--quick]
"""

from __future__ import annotations

import sys

from columba.gcs.cli import main

if __name__ == "__main__":
    main(["paper", *sys.argv[1:]])
