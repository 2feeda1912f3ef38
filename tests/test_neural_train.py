"""core.neural training (checkpoint save / resume), the backend and its pipeline hook."""

import numpy as np
import pytest
import torch

from planarrecon_blender.core.config import ReconConfig
from planarrecon_blender.core.detect.planes import FragmentPlane
from planarrecon_blender.core.errors import InputError, PlanarReconError
from planarrecon_blender.core.neural import backend as backend_mod
from planarrecon_blender.core.neural.backend import ENV_WEIGHTS, NeuralBackend, NeuralDetection
from planarrecon_blender.core.neural.data import save_fragment
from planarrecon_blender.core.neural.evaluate import oracle_detection
from planarrecon_blender.core.neural.model import PlanarReconNet
from planarrecon_blender.core.neural.train import (CHECKPOINT_NAME, WEIGHTS_NAME, Trainer, TrainConfig,
                                                   fragment_order, load_model, save_weights)
from planarrecon_blender.core.pipeline import Reconstructor
from tests.scenes import MemorySequence, orbit_poses, room_scene
from tests.test_neural_model import tiny_config, tiny_fragment


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("frags")
    for seed in (11, 12):
        save_fragment(d / f"room{seed}.npz", tiny_fragment(seed))
    return d


def test_fragment_order_is_a_seeded_permutation_per_epoch():
    first = [fragment_order(5, 1, s) for s in range(5)]
    second = [fragment_order(5, 1, s) for s in range(5, 10)]
    assert sorted(first) == list(range(5)) and sorted(second) == list(range(5))
    assert first == [fragment_order(5, 1, s) for s in range(5)]
    assert first != [fragment_order(5, 2, s) for s in range(5)] or second != [fragment_order(5, 2, s) for s in range(5, 10)]


def test_resumed_training_equals_uninterrupted_training(tmp_path, data_dir):
    cfg = TrainConfig(steps=3, log_every=1, checkpoint_minutes=1e9, lr=2e-3, seed=3)
    small = tiny_config(train_max_survivors=(200, 200), max_depth_m=1.5)
    straight = Trainer(data_dir, tmp_path / "a", cfg, small, resume=False, log=lambda m: None)
    straight.run()
    first = Trainer(data_dir, tmp_path / "b", cfg, small, resume=False, log=lambda m: None)
    first.run(stop_after=2)
    assert first.step == 2 and (tmp_path / "b" / CHECKPOINT_NAME).exists()
    resumed = Trainer(data_dir, tmp_path / "b", cfg, None, resume=True, log=lambda m: None)
    assert resumed.step == 2 and resumed.model.config == small
    resumed.run()
    assert resumed.step == 3
    a, b = straight.model.state_dict(), resumed.model.state_dict()
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    assert [h["step"] for h in resumed.history if "total" in h] == [1, 2, 3]
    # the weights file reproduces the model
    model, info = load_model(tmp_path / "b" / WEIGHTS_NAME)
    assert info["step"] == 3 and not model.training
    for k, v in model.state_dict().items():
        assert torch.equal(v, b[k]), k


def test_load_model_rejects_other_files(tmp_path):
    bad = tmp_path / "x.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(InputError, match="checkpoint"):
        load_model(bad)


def test_oracle_planes_match_the_ground_truth_planes():
    """Decoding + clustering on ground-truth voxel predictions gives the true planes, in the world frame."""
    frag = tiny_fragment(5)
    det, targets, L = oracle_detection(frag)
    assert isinstance(det, NeuralDetection) and len(det.planes) >= 3
    tree_ids = targets.table_ids[targets.point_row]
    gt_world = (targets.points - L[:3, 3]) @ L[:3, :3]
    from scipy.spatial import cKDTree

    tree = cKDTree(gt_world)
    by_id = {int(i): k for k, i in enumerate(frag.table_ids)}
    for p in det.planes:
        assert isinstance(p, FragmentPlane) and np.isclose(np.linalg.norm(p.normal), 1.0)
        _, idx = tree.query(p.points.astype(np.float64))
        ids, counts = np.unique(tree_ids[idx], return_counts=True)
        k = by_id[int(ids[np.argmax(counts)])]
        n_gt, d_gt = frag.table_normals[k], frag.table_offsets[k]
        assert abs(float(p.normal @ n_gt)) > np.cos(np.radians(2))
        assert abs(p.offset - np.sign(p.normal @ n_gt) * d_gt) < 0.01
        assert np.abs(p.points @ p.normal + p.offset).max() < 0.051
    assert det.points.shape == det.normals.shape and det.labels.shape == (len(det.points),)
    assert det.labels.max() == len(det.planes) - 1


def test_backend_returns_fragment_planes_in_the_pipeline_form(data_dir):
    torch.manual_seed(0)
    model = PlanarReconNet(tiny_config()).eval()
    frag = tiny_fragment(11)
    det = NeuralBackend(model=model).detect_arrays(list(frag.images), frag.K, frag.poses)
    assert isinstance(det, NeuralDetection)
    assert len(det.voxels) >= 1 and det.timings_ms["network"] > 0
    assert det.points.dtype == np.float32 and det.points.shape[1:] == (3,)
    assert all(isinstance(p, FragmentPlane) and p.points.shape[1:] == (3,) for p in det.planes)
    if len(det.planes):
        assert det.labels.max() < len(det.planes)


def test_neural_backend_needs_weights(monkeypatch, tmp_path):
    monkeypatch.setenv(ENV_WEIGHTS, str(tmp_path / "missing.pt"))
    with pytest.raises(InputError, match="does not exist"):
        backend_mod.require_weights()
    monkeypatch.delenv(ENV_WEIGHTS)
    monkeypatch.setattr(backend_mod, "SHIPPED_WEIGHTS", tmp_path / "none.pt")
    with pytest.raises(PlanarReconError, match="no trained weights"):
        backend_mod.require_weights()


def test_reconstructor_runs_the_neural_backend_end_to_end(monkeypatch, tmp_path):
    torch.manual_seed(0)
    path = save_weights(tmp_path / "w.pt", PlanarReconNet(tiny_config()).eval())
    monkeypatch.setenv(ENV_WEIGHTS, str(path))
    seq = MemorySequence(room_scene(0), orbit_poses(12), 96, 72, with_depth=False)
    cfg = ReconConfig(geometry="neural", fragment_keyframes=4)
    rec = Reconstructor(cfg)
    updates = list(rec.run(seq))
    assert rec.backend == "neural" and len(updates) >= 2
    res = rec.result
    assert res.complete and res.backend == "neural"
    for u in updates:
        assert set(u.timings_ms) >= {"geometry", "detect", "track", "total"}
        assert u.surface_points is not None and u.surface_points.shape[1:] == (3,)
        assert u.bounds is not None


def test_train_command_generates_rooms_trains_and_writes_weights(tmp_path):
    from planarrecon_blender.core.cli import main

    data, out = tmp_path / "frags", tmp_path / "run"
    rc = main(["train", "--data", str(data), "--generate", "1", "--data-seed", "7", "--out", str(out), "--steps", "1",
               "--image-size", "64x48", "--level-channels", "8,8,8", "--backbone-channels", "8,8,8"])
    assert rc == 0
    assert (data / "room00007.npz").exists()
    assert (out / WEIGHTS_NAME).exists() and (out / CHECKPOINT_NAME).exists()
    model, info = load_model(out / WEIGHTS_NAME)
    assert info["step"] == 1 and model.config.level_channels == (8, 8, 8) and model.config.image_width == 64
    assert '"step": 1' in (out / "train.log").read_text()


def test_geometric_normals_of_a_flat_patch_face_the_cameras():
    from planarrecon_blender.core.neural.backend import geometric_normals

    g = np.stack(np.meshgrid(np.arange(-10, 10), np.arange(-10, 10), indexing="ij"), -1).reshape(-1, 2) * 0.04
    pts = np.column_stack([g[:, 0], np.full(len(g), 2.0), g[:, 1]])     # the plane y = 2 m, cameras at the origin
    n = geometric_normals(torch.as_tensor(pts, dtype=torch.float32), 0.04).numpy()
    assert np.allclose(n, [0.0, -1.0, 0.0], atol=1e-5)


def test_each_clustering_ablation_scores_below_the_full_model_on_oracle_inputs():
    """The paper's ablations, fed with ground-truth voxel predictions: grouping without the votes
    splits planes into pieces, planes without the plane branch are less accurate."""
    from planarrecon_blender.core.neural.evaluate import oracle_fragment_scores

    frag = tiny_fragment(5)
    full = oracle_fragment_scores(frag)
    no_vote = oracle_fragment_scores(frag, variant="no_voting_branch")
    no_plane = oracle_fragment_scores(frag, variant="no_plane_branch")
    assert full["fscore"] > 0.9 and full["sc"] > 0.9
    assert no_vote["sc"] < full["sc"] - 0.1 and no_vote["fscore"] < full["fscore"]
    assert no_plane["acc_m"] > full["acc_m"] and no_plane["fscore"] < full["fscore"]


def test_unknown_neural_variant_is_refused():
    model = PlanarReconNet(tiny_config()).eval()
    with pytest.raises(InputError, match="unknown neural variant"):
        NeuralBackend(model=model, variant="no_backbone")


@pytest.mark.parametrize("variant", ["no_plane_branch", "no_voting_branch"])
def test_ablated_backend_returns_fragment_planes_in_the_pipeline_form(variant):
    torch.manual_seed(0)
    model = PlanarReconNet(tiny_config()).eval()
    frag = tiny_fragment(11)
    det = NeuralBackend(model=model, variant=variant).detect_arrays(list(frag.images), frag.K, frag.poses)
    assert det.points.shape == det.normals.shape and det.labels.shape == (len(det.points),)
    assert all(isinstance(p, FragmentPlane) and np.isclose(np.linalg.norm(p.normal), 1.0) for p in det.planes)


def test_reconstruct_command_passes_the_neural_variant_to_the_config():
    import argparse

    from planarrecon_blender.core.bench.runner import NEURAL_ABLATIONS
    from planarrecon_blender.core.commands import reconstruct

    parser = argparse.ArgumentParser()
    reconstruct.add_arguments(parser)
    for extra in NEURAL_ABLATIONS.values():                       # what the bench's ablation rows pass
        cfg = reconstruct.config_from_args(parser.parse_args(["seq", "--out", "o", "--geometry", "neural"] + extra))
        if extra[0] == "--neural-variant":
            assert cfg.neural_variant == extra[-1] and cfg.track.uses_learned_tracking("neural")
        else:
            assert extra == ["--no-learned-tracking"] and cfg.neural_variant == "full"
            assert not cfg.track.uses_learned_tracking("neural")
    cfg = reconstruct.config_from_args(parser.parse_args(["seq", "--out", "o"]))
    assert cfg.neural_variant == "full"
    assert cfg.track.uses_learned_tracking("neural") and not cfg.track.uses_learned_tracking("depth")
    cfg = reconstruct.config_from_args(parser.parse_args(["seq", "--out", "o", "--learned-tracking"]))
    assert cfg.track.uses_learned_tracking("mvs")
