"""The learned tracker (core.track.learned): Sinkhorn, decisions, labels, training, and the map hook."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from planarrecon_blender.core.config import TrackConfig
from planarrecon_blender.core.track.learned import (LearnedMatcher, PlaneMatcher, decide, log_sinkhorn, save_matcher)
from planarrecon_blender.core.track.learned_train import (_Recorder, label_problem, learned_decisions,
                                                          match_accuracy, train_matcher)
from planarrecon_blender.core.track.plane_map import PlaneMap
from tests.test_detect import VOXEL, room_cloud
from tests.test_track import face_of_plane, room_fragments


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_sinkhorn_gives_every_real_plane_unit_mass():
    torch.manual_seed(0)
    scores = torch.randn(4, 6)
    p = log_sinkhorn(scores, torch.tensor(0.5), iterations=200).exp()
    assert torch.allclose(p[:4].sum(1), torch.ones(4), atol=1e-4)          # fragment planes
    assert torch.allclose(p[:, :6].sum(0), torch.ones(6), atol=1e-4)       # candidates
    assert torch.isclose(p.sum(), torch.tensor(4 + 6 - 0.0) - p[4, 6] + p[4, 6], atol=1e-3)


def test_decisions_take_mutual_best_pairs_and_let_pieces_join():
    scores = torch.tensor([[5.0, -5.0], [-5.0, 5.0], [3.0, -5.0], [-5.0, -5.0]])  # row 2 is a piece of 0
    logp = log_sinkhorn(scores, torch.tensor(0.0), 50)
    column, primary = decide(logp, scores, torch.tensor(0.0))
    assert column.tolist() == [0, 1, 0, -1] and primary.tolist() == [True, True, False, False]


def _problems(seed: int, headings_list):
    """Labelled matching problems of a synthetic room seen in sectors (ground truth: face gid + 1; 0 = none)."""
    cloud = room_cloud(seed=seed, clutter=False)
    tree = cKDTree(cloud.points)
    out = []
    for headings in headings_list:
        rec = _Recorder()
        pm = PlaneMap(VOXEL, TrackConfig())
        pm.matcher = rec
        for k, planes in enumerate(room_fragments(cloud, headings)):
            pm.integrate([p for _, p in planes], k)
        out += [label_problem(p, tree, cloud.gt + 1) for p in rec.problems if p.overlap_voxels.shape[1]]
    return cloud, out


def test_labels_follow_the_faces_the_planes_were_cut_from():
    cloud, problems = _problems(3, [np.arange(0, 360, 45.0)])
    assert problems
    for pr in problems:
        assert (pr.f_gt >= 0).all() and (pr.c_gt >= 0).all()
        # a fragment plane's true match has its face; each candidate is the true match of at most one plane
        ok = pr.match >= 0
        assert (pr.c_gt[pr.match[ok]] == pr.f_gt[ok]).all()
        assert len(set(pr.match[ok].tolist())) == int(ok.sum())


def test_a_trained_matcher_tracks_a_room_it_did_not_see(tmp_path):
    _, train = _problems(3, [np.arange(0, 360, 45.0), np.arange(10, 370, 60.0), [0.0, 40.0, 80.0, 120.0, 160.0]])
    model = train_matcher(train, steps=400, seed=0)
    path = save_matcher(tmp_path / "m.pt", model)
    matcher = LearnedMatcher.load(path)
    cloud, test = _problems(21, [np.arange(5, 365, 50.0)])
    acc = match_accuracy(learned_decisions(matcher.model), test)
    assert acc["precision"] > 0.95 and acc["recall"] > 0.9
    # the map with the learned matcher: one plane per face, as with the geometric rule
    pm = PlaneMap(VOXEL, TrackConfig())
    pm.matcher = matcher
    for k, planes in enumerate(room_fragments(cloud, np.arange(5, 365, 50.0))):
        pm.integrate([p for _, p in planes], k)
    final = pm.planes()
    faces = sorted(face_of_plane(p, cloud.faces) for p in final)
    assert faces == sorted(f.gid for f in cloud.faces)


def test_an_untrained_matcher_is_not_a_trained_one():
    """The accuracy check above can fail: an untrained network does not track the room."""
    torch.manual_seed(0)
    _, test = _problems(21, [np.arange(5, 365, 50.0)])
    acc = match_accuracy(learned_decisions(PlaneMatcher().eval()), test)
    geo = match_accuracy(lambda p: p.geometric, test)
    assert geo["precision"] > 0.95 and geo["recall"] > 0.9
    assert min(acc["precision"], acc["recall"]) < 0.9


def test_bad_matcher_file_is_an_input_error(tmp_path):
    from planarrecon_blender.core.errors import InputError

    bad = tmp_path / "x.pt"
    bad.write_bytes(b"not torch")
    with pytest.raises(InputError, match="plane matcher"):
        LearnedMatcher.load(bad)


def test_shipped_matcher_loads_and_the_pipeline_uses_it_where_configured():
    from planarrecon_blender.core.config import ReconConfig
    from planarrecon_blender.core.pipeline import _default_plane_map
    from planarrecon_blender.core.track.learned import SHIPPED_MATCHER

    assert SHIPPED_MATCHER.is_file() and SHIPPED_MATCHER.stat().st_size < 1_000_000
    cfg = ReconConfig()
    assert isinstance(_default_plane_map(0.04, cfg.track, "neural").matcher, LearnedMatcher)
    assert _default_plane_map(0.04, cfg.track, "depth").matcher is None
    cfg.track.learned_tracking = True
    assert isinstance(_default_plane_map(0.04, cfg.track, "mvs").matcher, LearnedMatcher)


def test_train_tracker_command_labels_a_synth_room_and_writes_weights(tmp_path, capsys):
    import json

    from planarrecon_blender.core.cli import main
    from planarrecon_blender.core.synth.generate import SynthOptions, synthesize

    scene = tmp_path / "room"
    synthesize(scene, SynthOptions(seed=2, frames=60, width=160, height=120, engine="preview"), log=lambda _m: None)
    out, cache = tmp_path / "m.pt", tmp_path / "cache"
    rc = main(["train-tracker", "--scenes", f"{scene}@depth", "--val-scenes", f"{scene}@depth", "--out", str(out),
               "--cache", str(cache), "--steps", "50"])
    assert rc == 0
    report = json.loads(capsys.readouterr().out)
    for split in ("train", "val"):
        for rule in ("learned", "geometric"):
            r = report[split][rule]
            assert r["decisions"] > 0 and 0.0 <= r["precision"] <= 1.0 and 0.0 <= r["recall"] <= 1.0
    assert report["train"]["geometric"]["precision"] > 0.5          # the labels agree with a working tracker
    assert sorted(p.name for p in cache.iterdir()) == ["room_depth.pkl"]   # '@depth': no mvs run
    assert isinstance(LearnedMatcher.load(out), LearnedMatcher)


def test_without_shipped_weights_neural_falls_back_to_the_geometric_rule(monkeypatch, tmp_path):
    from planarrecon_blender.core.config import ReconConfig
    from planarrecon_blender.core.errors import InputError
    from planarrecon_blender.core.pipeline import _default_plane_map
    from planarrecon_blender.core.track import learned

    monkeypatch.setattr(learned, "SHIPPED_MATCHER", tmp_path / "none.pt")
    cfg = ReconConfig()
    assert _default_plane_map(0.04, cfg.track, "neural").matcher is None      # default: the rule
    cfg.track.learned_tracking = True
    with pytest.raises(InputError, match="plane matcher"):                    # asked for: an error
        _default_plane_map(0.04, cfg.track, "neural")
