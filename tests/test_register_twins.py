"""Registration that appearance decides (symmetric twins), the CAD frame kept, units, honest refusal,
and the tracker's twin check. Scenes are made here from procedural textured meshes."""
import threading
from dataclasses import replace

import numpy as np
import pytest
import trimesh

from devices.frame import Frame
from tracker.register.anchor import (LowConfidenceError, RegisterConfig, UnitError, alignment_stage, polished, register,
                                     resolve_twins)
from tracker.bench._scenes import INTR, make_scene
from tracker.cli import main
from tracker.core.geometry import make_T, rotation_error_deg
from tracker.model.meshes import apply_texture, procedural_shape, random_texture
from tracker.model.object_model import ObjectModel
from tracker.stage.render import Renderer
from tracker.model.shape import CadShape, parse_shape
from tracker.track.tracker import Tracker, TrackerConfig
from tracker.stage.twins import appearance_crop, box_turns, twin_transforms, twins_of
from tracker.core.types import Observation


def _obs(frame) -> Observation:
    return Observation.of(frame.rgb, frame.depth, frame.intrinsics.K, frame.mask)


def _textured_box(seed: int, extents=(0.11, 0.08, 0.05)) -> trimesh.Trimesh:
    rng = np.random.default_rng(seed)
    box = trimesh.creation.box(extents=extents).subdivide().subdivide()
    return apply_texture(box, random_texture(rng))


def _plain_box(extents=(0.11, 0.08, 0.05)) -> trimesh.Trimesh:
    box = trimesh.creation.box(extents=extents).subdivide().subdivide()
    box.visual.vertex_colors = np.tile([180, 120, 60, 255], (len(box.vertices), 1)).astype(np.uint8)
    return box


@pytest.fixture(scope="module")
def renderer():
    return Renderer()


@pytest.fixture(scope="module")
def box_scene(renderer):
    mesh = _textured_box(3)
    sc = make_scene(mesh, np.random.default_rng(5), renderer, occlusion=(0.0, 0.1))
    return mesh, sc


def test_box_turns_and_revolution_twins():
    assert len(twin_transforms(_plain_box())[0]) == 3          # D2: the three 180 deg turns
    can = procedural_shape("cylinder", np.random.default_rng(0))
    turns, exact = twin_transforms(can)
    assert len(turns) > 20 and exact.sum() > 20                 # steps about the axis, and flipped
    for S in box_turns(_plain_box()):
        assert np.allclose(S[:3, :3] @ S[:3, :3], np.eye(3), atol=1e-9)


def test_appearance_is_invariant_to_gain_and_offset_and_separates_a_shift():
    rng = np.random.default_rng(0)
    tex = random_texture(rng, 96)
    m = np.ones((96, 96), bool)
    lit = np.clip(tex.astype(float) * [0.6, 0.8, 1.1] + 30, 0, 255).astype(np.uint8)
    same = appearance_crop(tex, m, lit, None).score
    flipped = appearance_crop(tex, m, np.ascontiguousarray(lit[::-1, ::-1]), None).score
    assert same > 0.8 and same - flipped > 0.5


def test_registration_picks_the_textured_twin(box_scene, renderer, tmp_path):
    mesh, sc = box_scene
    path = tmp_path / "box.glb"
    mesh.export(str(path))
    reg = register(Observation.of(sc.rgb, sc.depth, sc.K, sc.visible), CadShape(str(path), "m"), None)
    assert rotation_error_deg(reg.T_cam_obj[:3, :3], sc.T_gt[:3, :3]) < 10
    assert not reg.ambiguous
    # started from each wrong twin, the twin stage turns it back, and the confidence separates them
    stage = alignment_stage(ObjectModel("box", mesh), None, renderer)
    obs = Observation.of(sc.rgb, sc.depth, sc.K, sc.visible)
    for S in box_turns(mesh):
        P, scores, v = resolve_twins(stage, obs, sc.T_gt @ S, [np.linalg.inv(S)])
        assert v.best == 1 and scores[1] > scores[0] + 0.05 and v.margin > 0.15


def test_untextured_symmetric_box_is_reported_ambiguous(renderer, tmp_path):
    mesh = _plain_box()
    sc = make_scene(mesh, np.random.default_rng(2), renderer, occlusion=(0.0, 0.05))
    path = tmp_path / "plain.glb"
    mesh.export(str(path))
    reg = register(Observation.of(sc.rgb, sc.depth, sc.K, sc.visible), CadShape(str(path), "m"), None)
    assert reg.ambiguous and reg.twin_poses is not None and len(reg.twin_poses) >= 2
    assert np.allclose(reg.twin_poses[0], reg.T_cam_obj)
    # every listed twin is a pose the shape fits: one of them is the ground truth up to the symmetry
    errs = [min(rotation_error_deg(T[:3, :3], (sc.T_gt @ S)[:3, :3]) for S in [np.eye(4)] + box_turns(mesh))
            for T in reg.twin_poses]
    assert max(errs) < 10


def test_off_centre_cad_mesh_keeps_its_frame(box_scene, tmp_path):
    mesh, sc = box_scene
    off = np.array([0.04, -0.03, 0.06])         # the file's origin is far from the box centre
    moved = mesh.copy()
    moved.apply_translation(off)
    T_gt_file = sc.T_gt @ make_T(np.eye(3), -off)   # the same physical pose, in the file's frame
    path = tmp_path / "offcentre.glb"
    moved.export(str(path))
    reg = register(Observation.of(sc.rgb, sc.depth, sc.K, sc.visible), CadShape(str(path), "m"), None)
    assert np.linalg.norm(reg.T_cam_obj[:3, 3] - T_gt_file[:3, 3]) < 0.01
    assert rotation_error_deg(reg.T_cam_obj[:3, :3], T_gt_file[:3, :3]) < 10
    assert np.allclose(reg.model.mesh.bounds, moved.bounds, atol=1e-6)
    reg.model.save(tmp_path / "model")
    loaded = ObjectModel.load(tmp_path / "model")
    assert np.allclose(loaded.mesh.bounds, moved.bounds, atol=1e-5)
    assert np.allclose(loaded.T_anchor, reg.T_cam_obj, atol=1e-6)


def test_cm_mesh_without_unit_is_a_named_error(box_scene, tmp_path):
    mesh, sc = box_scene
    cm = mesh.copy()
    cm.apply_scale(100.0)                        # 11 cm across, written in centimetres
    path = tmp_path / "box_cm.glb"
    cm.export(str(path))
    with pytest.raises(UnitError, match=r"most likely in cm.*@cm"):
        register(Observation.of(sc.rgb, sc.depth, sc.K, sc.visible), parse_shape(f"cad:{path}"), None)
    reg = register(Observation.of(sc.rgb, sc.depth, sc.K, sc.visible), parse_shape(f"cad:{path}@cm"), None)
    assert np.allclose(np.sort(reg.model.extents), np.sort(mesh.extents), rtol=1e-6)
    assert isinstance(parse_shape(f"cad:{path}", "cm"), CadShape) and parse_shape(f"cad:{path}", "cm").units == "cm"


def test_below_the_floor_raises_and_the_cli_writes_nothing(short_sequence, tmp_path, capsys):
    from devices import open_source
    with open_source(f"replay:{short_sequence}") as src:
        frame = next(iter(src))
    mesh_path = short_sequence / "object.glb"
    with pytest.raises(LowConfidenceError) as e:
        register(_obs(frame), CadShape(str(mesh_path), "m"), None,
                 RegisterConfig(min_confidence=1.01))
    assert e.value.registration is not None and e.value.registration.confidence < 1.01
    out = tmp_path / "model"
    rc = main(["register", "--anchor", str(short_sequence), "--mask", "recording", "--shape", f"cad:{mesh_path}@m",
               "--out", str(out), "--min-confidence", "1.01"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and not out.exists()
    assert any(line.startswith("any6d register: LowConfidenceError") for line in err)
    cm = trimesh.load(str(mesh_path), force="mesh")
    cm.apply_scale(100.0)
    cm.export(str(tmp_path / "cm.glb"))
    rc = main(["register", "--anchor", str(short_sequence), "--mask", "recording", "--shape",
               f"cad:{tmp_path / 'cm.glb'}", "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2 and not out.exists() and "UnitError" in err and "--units cm" in err


@pytest.mark.parametrize("recovery", ["worker", "inline"])
def test_tracker_switches_to_the_textured_twin(box_scene, renderer, caplog, recovery):
    """On the twin worker (the default) a switch found on one frame turns the next frame's pose; inline
    (no threads) the frame that checks switches."""
    mesh, sc = box_scene
    model = ObjectModel("box", mesh)
    frame = Frame(sc.rgb, sc.depth, INTR, 0, 0)
    S = box_turns(mesh)[0]
    caplog.set_level("INFO", logger="tracker.track.tracker")
    with Tracker(model, None, TrackerConfig(twin_every=1, twin_min_gap=1, recovery=recovery), renderer) as tr:
        tr.init(sc.T_gt @ S)                        # started on the wrong twin
        for i in range(3):
            est = tr.step(replace(frame, index=i, stamp_ns=i * 33_000_000))
            assert tr.wait_background()
        assert tr.stats.twin_switches >= 1
        assert est.state.value == "TRACKING"
        assert rotation_error_deg(est.T_cam_obj[:3, :3], sc.T_gt[:3, :3]) < 10
    assert any("symmetric twin" in r.message for r in caplog.records)
    assert not [t for t in threading.enumerate() if t.name.startswith("any6d-twins")]


def test_tracker_drops_a_twin_switch_for_an_earlier_tracking_run(box_scene, renderer):
    """A switch the worker found before the tracker was re-initialised is never applied."""
    mesh, sc = box_scene
    model = ObjectModel("box", mesh)
    frame = Frame(sc.rgb, sc.depth, INTR, 0, 0)
    S = box_turns(mesh)[0]
    with Tracker(model, None, TrackerConfig(twin_every=1, twin_min_gap=1), renderer) as tr:
        tr.init(sc.T_gt @ S)
        tr.step(frame)
        assert tr.wait_background() and tr.stats.twin_checks == 1
        tr.init(sc.T_gt @ S)                    # a new tracking run: the check's result is stale
        tr.step(replace(frame, index=1, stamp_ns=33_000_000))
        assert tr.stats.twin_switches == 0


def test_run_stops_on_a_cad_mesh_in_the_wrong_unit(short_sequence, tmp_path, capsys):
    cm = trimesh.load(str(short_sequence / "object.glb"), force="mesh")
    cm.apply_scale(100.0)
    cm.export(str(tmp_path / "cm.glb"))
    rc = main(["run", "--source", f"replay:{short_sequence}", "--shape", f"cad:{tmp_path / 'cm.glb'}",
               "--mask", "recording", "--no-zenoh", "--no-video", "--no-progress", "--max-frames", "3",
               "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert rc == 2 and "any6d run: UnitError" in err and "@cm" in err
    assert not (tmp_path / "out" / "model").exists()


def test_polish_holds_a_face_on_the_noisy_sensor(box_scene, renderer):
    # low-frequency depth noise let plain point-to-plane ICP slide the box 13 mm along its face from GT
    mesh, sc = box_scene
    stage = alignment_stage(ObjectModel("box", mesh), None, renderer)
    obs = Observation.of(sc.rgb, sc.depth, sc.K, sc.visible)
    for kw in ({}, {"quick": True}, {"colour": True}):
        T = polished(stage, obs, sc.T_gt[None], **kw)[0]
        assert np.linalg.norm(T[:3, 3] - sc.T_gt[:3, 3]) < 0.004, kw
        assert rotation_error_deg(T[:3, :3], sc.T_gt[:3, :3]) < 3, kw


@pytest.mark.parametrize("seed", [2, 4])
def test_appearance_leaves_out_an_occluding_hand_the_depth_shows(seed):
    """A hand over ~40% of a printed box: compared with it, the true pose's appearance falls toward its flips';
    with the frame's depth, the hand's pixels (in front of the render) are left out and the print decides."""
    from tracker.bench._scenes import make_scene
    from tracker.model.meshes import textured_ycb
    from tracker.stage.render import Renderer
    from tracker.stage.twins import appearance, box_turns
    renderer = Renderer()
    mesh = textured_ycb("003_cracker_box", seed=7)
    model = ObjectModel("box", mesh)
    sc = make_scene(mesh, np.random.default_rng(seed), renderer, occlusion=(0.35, 0.45))
    P = np.stack([sc.T_gt] + [sc.T_gt @ f for f in box_turns(mesh)])
    plain = [a.score for a in appearance(model, sc.rgb, sc.K, P, renderer)]
    seen = [a.score for a in appearance(model, sc.rgb, sc.K, P, renderer, depth=sc.depth, tau=0.01)]
    assert seen[0] > plain[0] + 0.1
    assert seen[0] > max(seen[1:]) + 0.2
