"""``planarrecon blend SEQ... --out DIR [--glb]``: headless batch through the bpy module.

One .blend (and optionally .glb) per sequence plus DIR/summary.json; exit code 1 when any sequence
failed (the others are still written). Inside a Blender binary use
``blender -b -P planarrecon_blender/batch_script.py -- SEQ... --out DIR`` instead.
"""

from __future__ import annotations

import argparse

from ..errors import PlanarReconError

GEOMETRIES = ("auto", "depth", "mvs", "neural")
DEVICES = ("cpu", "cuda")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    # the same options as operators/batch.py (kept here so `planarrecon --help` does not import bpy)
    parser.add_argument("sequences", nargs="+", help="posed sequence folders (or capture files)")
    parser.add_argument("--out", required=True, help="output folder: <name>.blend (+ .glb) per sequence, summary.json")
    parser.add_argument("--glb", action="store_true", help="also export <name>.glb (one node per plane, textured)")
    parser.add_argument("--geometry", choices=GEOMETRIES, default="auto", help="geometry backend (default: auto)")
    parser.add_argument("--device", choices=DEVICES, default="cpu", help="engine device (default: cpu)")
    parser.add_argument("--no-cameras", action="store_true", help="do not add the keyframe cameras")
    parser.add_argument("--camera-height", type=float, default=None, metavar="M",
                        help="captures without metric scale (COLMAP): the camera height above the floor "
                             "their scale estimate assumes, metres (default 1.5)")


def run(args: argparse.Namespace) -> int:
    try:
        import bpy  # noqa: F401
    except ImportError as exc:
        raise PlanarReconError(
            f"the blend command needs Blender's Python module bpy ({exc}); install it with pip install bpy==5.0.1 "
            "(CPython 3.11), or run blender -b -P planarrecon_blender/batch_script.py -- SEQ... --out DIR"
        ) from None
    from ...operators import batch

    return batch.run_args(args)
