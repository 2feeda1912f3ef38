"""The ``planarrecon`` console script.

Each subcommand lives in its own module with ``add_arguments(parser)`` and
``run(args) -> int``; those modules keep heavy imports inside ``run`` so that
``planarrecon --help`` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from .errors import PlanarReconError

# subcommand -> (module relative to this package, one-line help)
COMMANDS = {
    "reconstruct": (".commands.reconstruct", "reconstruct planes from a posed sequence"),
    "synth": (".synth.command", "render a synthetic room with exact ground truth"),
    "eval": (".eval.command", "score a reconstruction against ground truth"),
    "bench": (".commands.bench", "speed and quality on synthetic rooms, peers side by side"),
    "blend": (".commands.blend", "headless batch: sequences -> .blend (+ .glb) through bpy"),
    "train": (".commands.train", "train the neural backend's fragment network on synthetic rooms"),
    "train-tracker": (".commands.train_tracker", "train the learned tracker on reconstructions of synthetic rooms"),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="planarrecon", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    for name, (module_name, help_text) in COMMANDS.items():
        try:
            module = importlib.import_module(module_name, __package__)
        except ModuleNotFoundError as exc:
            if exc.name and exc.name.startswith(__package__):
                continue  # subcommand not available in this build
            raise
        p = sub.add_parser(name, help=help_text, description=help_text)
        module.add_arguments(p)
        p.set_defaults(_run=module.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args._run(args) or 0)
    except PlanarReconError as exc:
        print(f"planarrecon {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"planarrecon {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
