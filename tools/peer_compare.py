#!/usr/bin/env python3
"""Compare a patchcl render with a peer renderer's output of the same scene, pixel for pixel.

    python tools/peer_compare.py OUT/gl64          # reads OUT/gl64.png and OUT/gl64_depth.npy

The peer (../shared/peers/gl_tess) writes linear colour clamped to [0, 1] as 8-bit PNG (no sRGB
curve) and eye depth as .npy (+inf background); this renders the scene at the same size, quantises
its linear colour the same way, and prints coverage, colour and depth differences.
"""
import argparse
import json
import sys
from pathlib import Path

import numpy as np
import OpenImageIO as oiio

import patchcl
from patchcl.bench import peer_metrics

ROOT = Path(__file__).resolve().parents[1]


# The comparison lives in patchcl.bench (patchcl bench --peers uses it too).
compare = peer_metrics


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("peer_prefix", help="the peer's --out prefix (PREFIX.png and PREFIX_depth.npy)")
    ap.add_argument("--scene", default=str(ROOT / "scenes" / "teapot.json"), help="scene (default: the teapot)")
    ap.add_argument("--device", default=None, help="OpenCL device (default: PoCL)")
    ap.add_argument("--json", action="store_true", help="print JSON")
    a = ap.parse_args(argv)
    try:
        peer_depth = np.load(a.peer_prefix + "_depth.npy")
        peer_rgb = oiio.ImageBuf(a.peer_prefix + ".png").get_pixels(oiio.FLOAT)[..., :3]
    except (OSError, ValueError) as e:
        ap.error(f"cannot read the peer output {a.peer_prefix}: {e}")
    h, w = peer_depth.shape
    ours = patchcl.render(patchcl.load_scene(a.scene), patchcl.RenderOptions(width=w, height=h, device=a.device))
    m = compare(ours, peer_rgb, peer_depth)
    print(json.dumps(m) if a.json else "\n".join(f"{k:24s} {v:.6g}" for k, v in m.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
