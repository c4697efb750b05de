"""Synthetic sequences: replayed through the native reader with ground truth that matches the images."""
import json

import numpy as np

from devices import open_source
from tracker.object_model import ObjectModel, load_mesh
from tracker.render import Renderer
from tracker.sim import SimSpec, resolve


def test_replayed_sequence_gt_matches_depth(short_sequence):
    meta = json.loads((short_sequence / "meta.json").read_text())
    name = next(iter(meta["objects"]))
    model = ObjectModel(name, load_mesh(short_sequence / "object.glb", units="m"))
    r = Renderer(threads=1)
    n = 0
    with open_source(f"replay:{short_sequence}") as src:
        assert src.length == 24
        for f in src:
            T = f.gt[name]
            out = r.render(model.mesh, T, f.intrinsics)
            vis = f.mask & (f.depth > 0)
            if vis.sum() < 50:
                continue
            # where the object is visible, the noisy sensor depth agrees with the GT rendering
            err = np.abs(f.depth[vis] - out.depth[0][vis])
            assert np.median(err) < 0.004
            assert (out.mask[0] | ~f.mask).mean() > 0.99  # the visible mask lies inside the GT silhouette
            n += 1
    assert n > 15


def test_spec_parsing_and_cache(tmp_path):
    spec = SimSpec.parse("object=shape:box:1,frames=3,width=160,height=120,fx=150,profile=fast,seed=2")
    assert spec.frames == 3 and spec.profile == "fast" and spec.width == 160
    a = resolve("object=shape:box:1,frames=3,width=160,height=120,fx=150,profile=fast,seed=2", tmp_path)
    mtime = (a / "meta.json").stat().st_mtime
    b = resolve("object=shape:box:1,frames=3,width=160,height=120,fx=150,profile=fast,seed=2", tmp_path)
    assert a == b and (b / "meta.json").stat().st_mtime == mtime
    import pytest
    with pytest.raises(ValueError, match="profile"):
        SimSpec.parse("profile=zigzag")
    with pytest.raises(ValueError, match="bad item"):
        SimSpec.parse("speed=3")


def test_trajectory_profiles_move_as_specified():
    from tracker.sim import trajectory
    rng = np.random.default_rng(0)
    fast = trajectory(SimSpec(profile="fast", frames=90), rng, 0.15)
    smooth = trajectory(SimSpec(profile="smooth", frames=90), np.random.default_rng(0), 0.15)
    def speeds(P):
        v = np.linalg.norm(np.diff(P[:, :3, 3], axis=0), axis=1) * 30
        w = [np.degrees(np.arccos(np.clip((np.trace(P[i + 1, :3, :3] @ P[i, :3, :3].T) - 1) / 2, -1, 1))) * 30
             for i in range(len(P) - 1)]
        return v.max(), max(w)
    vf, wf = speeds(fast)
    vs, ws = speeds(smooth)
    assert vf <= 0.51 and wf <= 181 and wf > 150
    assert ws < 45 and vs < 0.13
