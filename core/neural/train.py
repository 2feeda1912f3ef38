"""Training the fragment network on saved fragments (``planarrecon train``).

One fragment per step (batch 1), fragments in a seeded random order per epoch, AdamW (official
betas, weight decay 0), gradients clipped at norm 5, learning rate halved at 50 %, 75 % and 90 %
of the steps (the official MultiStepLR with gamma 0.5). Checkpoints (``last.pt``: model,
optimiser, scheduler, step, RNG states, loss history; written atomically) every few minutes and
at the end, so a run can be stopped and resumed with the same results as an uninterrupted one
(the fragment order depends only on the seed and the step). ``weights.pt`` holds the model alone
(config + state dict): what the ``neural`` backend loads.
"""

from __future__ import annotations

import json
import math
import os
import pickle
import random
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from ..errors import InputError
from .data import FragmentTargets, list_fragment_files, load_fragment
from .losses import total_loss
from .model import ModelConfig, PlanarReconNet, prepare_input

CHECKPOINT_NAME = "last.pt"
WEIGHTS_NAME = "weights.pt"


@dataclass
class TrainConfig:
    """What a training run does. Times in minutes."""

    steps: int = 1000
    lr: float = 1e-3
    grad_clip: float = 5.0
    seed: int = 1
    checkpoint_minutes: float = 5.0
    #: stop (with a checkpoint) after this long, even before ``steps``; None = no limit
    time_limit_minutes: float | None = None
    log_every: int = 10
    #: lr x 0.5 at these fractions of ``steps``
    lr_milestones: tuple[float, ...] = (0.5, 0.75, 0.9)


def set_seeds(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % (2 ** 32))
    torch.manual_seed(seed)


def fragment_order(n_fragments: int, seed: int, step: int) -> int:
    """Index of the fragment used at ``step``: a seeded permutation per epoch."""
    epoch, k = divmod(step, n_fragments)
    perm = np.random.default_rng([seed, epoch]).permutation(n_fragments)
    return int(perm[k])


def _atomic_save(obj, path: Path) -> None:
    tmp = path.with_name(path.name + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def save_weights(path: str | Path, model: PlanarReconNet, info: dict | None = None) -> Path:
    """Model only (config + state dict + info), what ``load_model`` reads."""
    path = Path(path)
    _atomic_save({"format": "planarrecon-neural", "version": 1, "model_config": model.config.to_dict(),
                  "state_dict": model.state_dict(), "info": info or {}}, path)
    return path


def load_model(path: str | Path, device: str | torch.device = "cpu") -> tuple[PlanarReconNet, dict]:
    """A network from ``weights.pt`` or ``last.pt``, in eval mode, and its info dict."""
    path = Path(path)
    try:
        ck = torch.load(path, map_location=device, weights_only=False)
        cfg = ModelConfig.from_dict(ck["model_config"])
        state = ck["state_dict"] if "state_dict" in ck else ck["model"]
        model = PlanarReconNet(cfg)
        model.load_state_dict(state)
    except (OSError, KeyError, RuntimeError, ValueError, TypeError, EOFError, pickle.UnpicklingError) as exc:
        raise InputError(f"not a neural backend checkpoint ({exc})", path) from exc
    model.to(device).eval()
    return model, dict(ck.get("info", {}))


def _lr_lambda(cfg: TrainConfig) -> Callable[[int], float]:
    marks = [int(f * cfg.steps) for f in cfg.lr_milestones]
    return lambda step: 0.5 ** sum(step >= m for m in marks)


class Trainer:
    """Owns the model, optimiser and checkpoints of one run in ``out_dir``."""

    def __init__(self, data_dir: str | Path, out_dir: str | Path, train_cfg: TrainConfig,
                 model_cfg: ModelConfig | None = None, resume: bool = True, log: Callable[[str], None] = print,
                 device: str = "cpu", init_weights: str | Path | None = None):
        self.files = list_fragment_files(data_dir)
        if not self.files:
            raise InputError("no training fragments (*.npz) in the folder", data_dir)
        self.out = Path(out_dir)
        self.out.mkdir(parents=True, exist_ok=True)
        self.cfg = train_cfg
        self.log = log
        self.device = torch.device(device)
        ck_path = self.out / CHECKPOINT_NAME
        ck = torch.load(ck_path, map_location="cpu", weights_only=False) if resume and ck_path.exists() else None
        init = None
        if ck is not None:
            model_cfg = ModelConfig.from_dict(ck["model_config"])
        elif init_weights is not None:
            init = torch.load(init_weights, map_location="cpu", weights_only=False)
            model_cfg = ModelConfig.from_dict(init["model_config"])
        set_seeds(train_cfg.seed)
        self.model = PlanarReconNet(model_cfg or ModelConfig()).to(self.device)
        if init is not None:
            state = init["state_dict"] if "state_dict" in init else init["model"]
            missing, unexpected = self.model.load_state_dict(state, strict=False)
            log(f"initialised from {init_weights} (new: {len(missing)} tensors, unused: {len(unexpected)})")
        self.opt = torch.optim.AdamW(self.model.parameters(), lr=train_cfg.lr, betas=(0.9, 0.999), weight_decay=0.0)
        self.sched = torch.optim.lr_scheduler.LambdaLR(self.opt, _lr_lambda(train_cfg))
        self.step = 0
        self.history: list[dict] = []
        if ck is not None:
            self.model.load_state_dict(ck["model"])
            self.opt.load_state_dict(ck["optimizer"])
            self.sched.load_state_dict(ck["scheduler"])
            self.step = int(ck["step"])
            self.history = list(ck.get("history", []))
            torch.set_rng_state(ck["rng"]["torch"])
            np.random.set_state(ck["rng"]["numpy"])
            random.setstate(ck["rng"]["python"])
            log(f"resumed from {ck_path} at step {self.step}")

    def checkpoint(self) -> Path:
        path = self.out / CHECKPOINT_NAME
        _atomic_save({"model": self.model.state_dict(), "optimizer": self.opt.state_dict(),
                      "scheduler": self.sched.state_dict(), "step": self.step,
                      "model_config": self.model.config.to_dict(), "train_config": asdict(self.cfg),
                      "history": self.history,
                      "rng": {"torch": torch.get_rng_state(), "numpy": np.random.get_state(),
                              "python": random.getstate()}}, path)
        save_weights(self.out / WEIGHTS_NAME, self.model,
                     {"step": self.step, "train_config": asdict(self.cfg), "fragments": len(self.files)})
        return path

    def train_step(self, frag_index: int) -> dict[str, float]:
        cfg = self.model.config
        frag = load_fragment(self.files[frag_index])
        inp = prepare_input(frag.images, frag.K, frag.poses, cfg).to(self.device)
        targets = FragmentTargets(frag, inp.local_from_world, self.model.anchors.cpu().numpy(), cfg.max_depth_m,
                                  min_views=cfg.min_views)
        self.model.train()
        outputs = self.model(inp, targets)
        loss, log = total_loss(outputs, cfg.distance_scale_m)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        gnorm = torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.cfg.grad_clip)
        if torch.isfinite(gnorm):
            self.opt.step()
        self.sched.step()
        log["grad_norm"] = float(gnorm)
        log["voxels"] = [int(len(o.coords)) for o in outputs]
        log["fragment"] = self.files[frag_index].name
        return log

    def run(self, validate: Callable[[PlanarReconNet], dict] | None = None,
            stop_after: int | None = None) -> list[dict]:
        """Train until ``steps`` (or the time limit, or ``stop_after`` steps of this call), then
        checkpoint; returns the history of logged steps."""
        t_start = time.time()
        t_ck = t_start
        running: dict[str, float] = {}
        n_run = 0
        first = self.step
        while self.step < self.cfg.steps:
            if stop_after is not None and self.step - first >= stop_after:
                break
            if self.cfg.time_limit_minutes is not None and time.time() - t_start > 60 * self.cfg.time_limit_minutes:
                self.log(f"time limit reached at step {self.step}")
                break
            t0 = time.time()
            rec = self.train_step(fragment_order(len(self.files), self.cfg.seed, self.step))
            self.step += 1
            for k, v in rec.items():
                if isinstance(v, float) and math.isfinite(v):
                    running[k] = running.get(k, 0.0) + v
            n_run += 1
            if self.step % self.cfg.log_every == 0 or self.step == self.cfg.steps:
                mean = {k: v / n_run for k, v in running.items()}
                entry = {"step": self.step, "lr": self.sched.get_last_lr()[0], "sec_per_step": time.time() - t0,
                         "elapsed_min": (time.time() - t_start) / 60, **mean, "voxels": rec["voxels"]}
                self.history.append(entry)
                self.log(json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in entry.items()}))
                running, n_run = {}, 0
            if time.time() - t_ck > 60 * self.cfg.checkpoint_minutes:
                self._checkpoint_and_validate(validate)
                t_ck = time.time()
        self._checkpoint_and_validate(validate)
        return self.history

    def _checkpoint_and_validate(self, validate) -> None:
        if validate is not None:
            metrics = validate(self.model)
            self.history.append({"step": self.step, "validation": metrics})
            self.log(json.dumps({"step": self.step, "validation": metrics}))
        path = self.checkpoint()
        self.log(f"checkpoint {path} (step {self.step})")
