"""``planarrecon train-tracker``: train the learned tracker (core.track.learned) on synth scenes.

    planarrecon train-tracker --scenes S1,S2,... --out MATCHER.pt [--geometry depth,mvs]
                              [--val-scenes V1,V2] [--steps 3000] [--cache DIR]

Every scene (a ``planarrecon synth`` folder) is reconstructed with each geometry backend and the
geometric tracker; each fragment's matching problem is labelled with the scene's ground truth.
The matcher trains on the problems of --scenes; --val-scenes are scored against the geometric
rule (precision / recall of the joins). --cache keeps the labelled problems per scene and backend.
A scene written ``DIR@depth`` (or ``@mvs``) uses only that backend.
"""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenes", required=True, help="comma-separated synth scene folders to train on")
    parser.add_argument("--val-scenes", default="", help="comma-separated synth scene folders to score on")
    parser.add_argument("--geometry", default="depth,mvs", help="backends whose matching problems are used")
    parser.add_argument("--out", required=True, metavar="PT", help="weights file to write")
    parser.add_argument("--steps", type=int, default=3000, help="training steps, one problem each (3000)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--cache", default=None, metavar="DIR", help="keep the labelled problems here")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")


def _problems(scenes: list[str], backends: list[str], cache, log) -> list:
    import pickle
    from pathlib import Path

    from ..io.atomic import write_bytes_atomic
    from ..track.learned_train import collect_problems

    out = []
    for entry in scenes:
        scene, _, only = entry.partition("@")
        for g in ([only] if only else backends):
            path = None if cache is None else Path(cache) / f"{Path(scene).name}_{g}.pkl"
            if path is not None and path.exists():
                with open(path, "rb") as fh:
                    probs = pickle.load(fh)
            else:
                probs = collect_problems(scene, g, log=log)
                if path is not None:
                    write_bytes_atomic(path, pickle.dumps(probs))
            out.extend(probs)
    return out


def run(args: argparse.Namespace) -> int:
    import json
    import sys

    import torch

    from ..errors import InputError
    from ..track.learned import save_matcher
    from ..track.learned_train import learned_decisions, match_accuracy, train_matcher

    torch.set_num_threads(max(1, args.threads))

    def log(msg: str) -> None:
        print(msg, file=sys.stderr, flush=True)

    split = lambda s: [x.strip() for x in s.split(",") if x.strip()]  # noqa: E731
    backends = split(args.geometry)
    train = _problems(split(args.scenes), backends, args.cache, log)
    if not train:
        raise InputError("no matching problems in the training scenes (too short to have two fragments?)")
    log(f"{len(train)} training problems")
    model = train_matcher(train, args.steps, args.seed, log=log)
    report = {"train": {"learned": match_accuracy(learned_decisions(model), train),
                        "geometric": match_accuracy(lambda p: p.geometric, train)}}
    val = _problems(split(args.val_scenes), backends, args.cache, log) if args.val_scenes else []
    if val:
        report["val"] = {"learned": match_accuracy(learned_decisions(model), val),
                         "geometric": match_accuracy(lambda p: p.geometric, val)}
    save_matcher(args.out, model, {"scenes": split(args.scenes), "geometry": backends, "steps": args.steps,
                                   "seed": args.seed, "report": report})
    print(json.dumps(report, indent=1))
    return 0
