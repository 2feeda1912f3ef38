"""``planarrecon train --data DIR --out DIR``: train the ``neural`` backend's fragment network.

    planarrecon train --data FRAGS --out RUN [--generate N] [--generate-synth N] [--steps N] [--threads 1]
                      [--time-limit MIN] [--val VAL_FRAGS] [--no-resume]

--generate N first writes N analytic training rooms into --data (seeded, existing files kept);
--generate-synth N the fragments of N rendered synth rooms (preview renderer, seeds from
--synth-seed), closer to real frames than the analytic rooms.
A run resumes from RUN/last.pt unless --no-resume. RUN/weights.pt is what the backend loads
(``PLANARRECON_NEURAL_WEIGHTS=RUN/weights.pt planarrecon reconstruct ... --geometry neural``).
"""

from __future__ import annotations

import argparse


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"size must look like 256x192, not {text!r}") from None
    if w < 16 or h < 16 or w % 16 or h % 16:
        raise argparse.ArgumentTypeError(f"size {text!r}: both sides must be multiples of 16, at least 16")
    return w, h


def _channels(text: str) -> tuple[int, int, int]:
    try:
        c = tuple(int(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"channels must look like 24,16,16, not {text!r}") from None
    if len(c) != 3 or min(c) < 1:
        raise argparse.ArgumentTypeError(f"channels {text!r}: three positive integers")
    return c  # type: ignore[return-value]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", required=True, metavar="DIR", help="folder of training fragments (*.npz)")
    parser.add_argument("--out", required=True, metavar="DIR", help="run folder: last.pt, weights.pt, train.log")
    parser.add_argument("--generate", type=int, default=0, metavar="N",
                        help="first write N analytic room fragments into --data (existing ones are kept)")
    parser.add_argument("--data-seed", type=int, default=0, help="seed of the first generated room (default 0)")
    parser.add_argument("--generate-synth", type=int, default=0, metavar="N",
                        help="first write the fragments of N rendered synth rooms into --data (preview renderer; "
                             "existing rooms are kept)")
    parser.add_argument("--synth-seed", type=int, default=200, help="seed of the first rendered synth room (default 200)")
    parser.add_argument("--steps", type=int, default=1000, help="training steps, one fragment each (default 1000)")
    parser.add_argument("--lr", type=float, default=1e-3, help="AdamW learning rate (default 1e-3)")
    parser.add_argument("--seed", type=int, default=1, help="seed of weights and fragment order (default 1)")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")
    parser.add_argument("--device", default="cpu", choices=["cpu", "cuda"], help="torch device (default cpu)")
    parser.add_argument("--checkpoint-minutes", type=float, default=5.0, help="checkpoint interval (default 5)")
    parser.add_argument("--time-limit", type=float, default=None, metavar="MIN",
                        help="stop with a checkpoint after this many minutes")
    parser.add_argument("--val", default=None, metavar="DIR", help="validation fragments, scored at each checkpoint")
    parser.add_argument("--val-fragments", type=int, default=6, help="validation fragments used (default 6)")
    parser.add_argument("--no-resume", action="store_true", help="start afresh even if --out has a checkpoint")
    parser.add_argument("--init", default=None, metavar="PT",
                        help="start a new run from these weights (layers it lacks start fresh; new optimiser)")
    parser.add_argument("--image-size", type=_size, default=None, metavar="WxH", help="network input (256x192)")
    parser.add_argument("--level-channels", type=_channels, default=None, metavar="A,B,C",
                        help="sparse widths at 16/8/4 cm (24,16,16)")
    parser.add_argument("--backbone-channels", type=_channels, default=None, metavar="A,B,C",
                        help="FPN widths at strides 4/8/16 (16,24,32)")


def run(args: argparse.Namespace) -> int:
    import sys
    from pathlib import Path

    import torch

    from ..errors import InputError
    from ..neural.data import generate_room_fragments, generate_synth_fragments
    from ..neural.model import ModelConfig
    from ..neural.train import Trainer, TrainConfig

    if args.steps < 1:
        raise InputError(f"--steps must be at least 1, not {args.steps}")
    if args.threads < 1:
        raise InputError(f"--threads must be at least 1, not {args.threads}")
    torch.set_num_threads(args.threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    log_file = open(out / "train.log", "a", buffering=1)

    def log(msg: str) -> None:
        print(msg, file=log_file)
        print(msg, file=sys.stderr, flush=True)

    if args.generate > 0:
        log(f"generating {args.generate} room fragments in {args.data}")
        generate_room_fragments(args.data, args.generate, args.data_seed)
    if args.generate_synth > 0:
        log(f"rendering {args.generate_synth} synth rooms into {args.data}")
        generate_synth_fragments(args.data, args.generate_synth, args.synth_seed, log=log)
    mcfg = ModelConfig()
    if args.image_size is not None:
        mcfg.image_width, mcfg.image_height = args.image_size
    if args.level_channels is not None:
        mcfg.level_channels = args.level_channels
    if args.backbone_channels is not None:
        mcfg.backbone_channels = args.backbone_channels
    tcfg = TrainConfig(steps=args.steps, lr=args.lr, seed=args.seed, checkpoint_minutes=args.checkpoint_minutes,
                       time_limit_minutes=args.time_limit)
    trainer = Trainer(args.data, out, tcfg, mcfg, resume=not args.no_resume, log=log, device=args.device,
                      init_weights=args.init)
    validate = None
    if args.val:
        from ..neural.data import list_fragment_files
        from ..neural.evaluate import validation_metrics

        val_files = list_fragment_files(args.val)[: max(1, args.val_fragments)]
        if not val_files:
            raise InputError("no validation fragments (*.npz) in the folder", args.val)
        validate = lambda model: validation_metrics(model, val_files)  # noqa: E731
    try:
        trainer.run(validate)
    except KeyboardInterrupt:
        trainer.checkpoint()
        log(f"interrupted: checkpoint at step {trainer.step}")
        raise
    finally:
        log_file.close()
    return 0
