"""The analytic test renderer itself: depth and ids must agree with the planes."""

import numpy as np

from tests.scenes import MemorySequence, orbit_poses, room_scene


def test_rendered_depth_lies_on_the_labelled_planes():
    quads = room_scene(seed=1)
    seq = MemorySequence(quads, orbit_poses(4), 80, 60)
    by_id = {q.plane_id: q for q in quads}
    for i in range(len(seq)):
        f = seq.frame(i)
        _, _, ids = __import__("tests.scenes", fromlist=["render"]).render(quads, f.K_color, f.pose, 80, 60)
        assert (f.depth_m > 0).mean() > 0.99  # inside a closed room every ray hits
        v, u = np.nonzero(f.depth_m > 0)
        z = f.depth_m[v, u]
        pts_cam = np.stack([(u + 0.5 - f.K_color[0, 2]) / f.K_color[0, 0] * z,
                            (v + 0.5 - f.K_color[1, 2]) / f.K_color[1, 1] * z, z], -1)
        pts = pts_cam @ f.pose[:3, :3].T + f.pose[:3, 3]
        for pid in np.unique(ids[v, u]):
            q = by_id[int(pid)]
            sel = ids[v, u] == pid
            assert np.abs(pts[sel] @ q.normal + q.offset).max() < 1e-6
        assert f.color.std() > 5  # textured, not blank
