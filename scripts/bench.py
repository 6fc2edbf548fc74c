#!/usr/bin/env python3
"""Same as ``trackerd bench``: python scripts/bench.py [--devices cpu,cuda:0] [--frames 100] ..."""
import sys

from trackerd.cli import main

if __name__ == "__main__":
    raise SystemExit(main(["bench", *sys.argv[1:]]))
