#!/usr/bin/env python3
"""Benchmark a scene: the same as `patchcl bench` (see host/bench.py and `patchcl bench --help`).

    python tools/bench.py                                # teapot, 512x512 and 1024x1024, PoCL
    python tools/bench.py --sizes 256 --runs 3 --device 0:0 --json
"""
import sys

from patchcl.cli import main

if __name__ == "__main__":
    sys.exit(main(["bench", *sys.argv[1:]]))
