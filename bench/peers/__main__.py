"""`python -m bench.peers`: the comparison (bench/peers/compare.py)."""

import sys

from bench.peers.compare import main

sys.exit(main())
