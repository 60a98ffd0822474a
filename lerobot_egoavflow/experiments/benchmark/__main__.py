"""``python -m lerobot_egoavflow.experiments.benchmark``: the same as ``egoavflow-benchmark``."""

import sys

from lerobot_egoavflow.experiments.benchmark.cli import main

sys.exit(main())
