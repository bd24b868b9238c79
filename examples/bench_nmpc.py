"""NMPC benchmark: ``python examples/bench_nmpc.py [--json FILE] [--seconds S]`` (= ``quadload bench nmpc``)."""

import sys

from toolkit.cli import main

if __name__ == "__main__":
    sys.exit(main(["bench", "nmpc", *sys.argv[1:]]))
