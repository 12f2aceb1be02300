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

ROOT = Path(__file__).resolve().parents[1]


def compare(ours, peer_rgb, peer_depth):
    """Differences of a RenderResult against a peer's 8-bit linear RGB and depth arrays."""
    mine = np.round(np.clip(ours.color, 0, 1) * 255)
    cov_a, cov_b = np.isfinite(ours.z), np.isfinite(peer_depth)
    both = cov_a & cov_b
    diff = np.abs(mine - np.round(peer_rgb * 255))[both].max(-1)
    rel = np.abs(ours.z[both] - peer_depth[both]) / peer_depth[both]
    pct = lambda a, q: float(np.percentile(a, q)) if a.size else 0.0
    return {"coverage_ours": float(cov_a.mean()), "coverage_peer": float(cov_b.mean()),
            "coverage_xor_px": int((cov_a ^ cov_b).sum()), "coverage_ours_only_px": int((cov_a & ~cov_b).sum()),
            "rgb_absdiff_mean_255": float(diff.mean()) if diff.size else 0.0,
            "rgb_frac_px_gt8": float((diff > 8).mean()) if diff.size else 0.0,
            "depth_rel_mean": float(rel.mean()) if rel.size else 0.0, "depth_rel_p99": pct(rel, 99)}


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
