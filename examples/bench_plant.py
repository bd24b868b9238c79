"""Plant-alone benchmark: ``python examples/bench_plant.py [--json FILE]`` (= ``quadload bench plant``)."""

import sys

from toolkit.cli import main

if __name__ == "__main__":
    sys.exit(main(["bench", "plant", *sys.argv[1:]]))
