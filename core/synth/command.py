"""``planarrecon synth``: render a synthetic room with exact ground truth.

    planarrecon synth --seed N --out DIR [--frames N] [--size WxH] [--depth-noise/--no-depth-noise]
                      [--motion-blur] [--engine cycles|workbench|preview] [--samples N] ...
"""

from __future__ import annotations

import argparse

from ..errors import InputError


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = text.lower().split("x")
        size = int(w), int(h)
    except ValueError:
        raise argparse.ArgumentTypeError(f"size must look like 320x240, not {text!r}") from None
    if min(size) < 8 or max(size) > 8192:
        raise argparse.ArgumentTypeError(f"size {text!r} out of range (8..8192 pixels per side)")
    return size


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--seed", type=int, default=0, help="random seed: same seed, same files (default 0)")
    parser.add_argument("--out", required=True, help="output scene folder (ScanNet-style layout plus gt/)")
    parser.add_argument("--frames", type=int, default=60, help="number of frames (default 60)")
    parser.add_argument("--size", type=_size, default=(320, 240), metavar="WxH",
                        help="image size in pixels (default 320x240)")
    parser.add_argument("--hfov", type=float, default=None, metavar="DEG",
                        help="horizontal field of view in degrees (default: random 58-70 from the seed)")
    parser.add_argument("--room", choices=("rect", "L"), default=None, help="room shape (default: random)")
    parser.add_argument("--depth-noise", action=argparse.BooleanOptionalAction, default=True,
                        help="structured-light depth noise, quantisation and holes (default on)")
    parser.add_argument("--max-depth", type=float, default=5.0, metavar="M",
                        help="noisy depth's working range in metres; farther pixels are holes (default 5.0)")
    parser.add_argument("--rgb-noise", action=argparse.BooleanOptionalAction, default=True,
                        help="shot and read noise on the colour frames (default on)")
    parser.add_argument("--motion-blur", action="store_true", help="camera motion blur (Cycles)")
    parser.add_argument("--engine", choices=("cycles", "workbench", "preview"), default="cycles",
                        help="colour renderer: cycles (default), workbench, or preview (numpy, no Blender)")
    parser.add_argument("--samples", type=int, default=4, help="Cycles samples per pixel (default 4, denoised)")
    parser.add_argument("--no-denoise", action="store_true", help="turn OpenImageDenoise off")
    parser.add_argument("--jpeg-quality", type=int, default=92, help="JPEG quality of color/N.jpg (default 92)")
    parser.add_argument("--threads", type=int, default=0, help="render threads (default 0: all cores)")
    parser.add_argument("--trajectory", choices=("walk", "photos"), default="walk",
                        help="walk (default): a handheld video's frames; photos: a set of still photos taken "
                             "from a few spots, turning on each")
    parser.add_argument("--overwrite", action="store_true", help="replace a scene already in --out")


def run(args: argparse.Namespace) -> int:
    import time

    from .generate import SynthOptions, synthesize
    from .noise import DepthNoiseModel

    if args.frames < 1:
        raise InputError(f"--frames must be at least 1, not {args.frames}")
    if args.samples < 1:
        raise InputError(f"--samples must be at least 1, not {args.samples}")
    if not 1 <= args.jpeg_quality <= 100:
        raise InputError(f"--jpeg-quality must be 1..100, not {args.jpeg_quality}")
    if args.max_depth <= 0.3:
        raise InputError(f"--max-depth must be more than 0.3 m, not {args.max_depth}")
    options = SynthOptions(
        seed=args.seed, frames=args.frames, width=args.size[0], height=args.size[1], hfov_deg=args.hfov,
        room_kind=args.room, depth_noise=args.depth_noise, rgb_noise=args.rgb_noise, motion_blur=args.motion_blur,
        samples=args.samples, denoise=not args.no_denoise, engine=args.engine, jpeg_quality=args.jpeg_quality,
        threads=args.threads, overwrite=args.overwrite, depth_model=DepthNoiseModel(max_depth_m=args.max_depth),
        trajectory=args.trajectory,
    )
    t0 = time.perf_counter()
    print(f"planarrecon synth: seed {args.seed}, {args.frames} frames at {args.size[0]}x{args.size[1]} -> {args.out}")
    summary = synthesize(args.out, options)
    print(f"planarrecon synth: {summary['planes']} planes, {summary['clutter']} clutter meshes, "
          f"{summary['frames']} frames in {time.perf_counter() - t0:.1f} s "
          f"(ground truth {summary['ground_truth_s']:.1f} s, colour {summary['color_s']:.1f} s)")
    return 0
