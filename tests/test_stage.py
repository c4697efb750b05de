"""The one stage (refine -> polish -> score) on one Observation: what registration, estimate, tracking and
recovery all call."""
import numpy as np
import pytest

from tracker.bench._scenes import make_scene
from tracker.core.geometry import make_T, rotation_error_deg, rotvec_to_mat
from tracker.model.meshes import HELDOUT_SEED0, textured_shape
from tracker.model.object_model import ObjectModel
from tracker.stage.render import Renderer
from tracker.stage.stage import Stage, StageConfig
from tracker.core.types import Observation, clean_depth


@pytest.fixture(scope="module")
def scene():
    renderer = Renderer()
    mesh = textured_shape("box", HELDOUT_SEED0)
    sc = make_scene(mesh, np.random.default_rng(3), renderer, occlusion=(0.1, 0.2))
    return ObjectModel("box", mesh), sc, renderer


def test_observation_cleans_depth_once():
    d = np.array([[0.5, np.nan], [np.inf, -np.inf]], np.float32)
    obs = Observation.of(np.zeros((2, 2, 3), np.uint8), d, np.eye(3))
    assert obs.depth.dtype == np.float32 and obs.depth.tolist() == [[0.5, 0.0], [0.0, 0.0]]
    good = np.ones((2, 2), np.float32)
    assert clean_depth(good) is good      # nothing to clean: no copy


@pytest.mark.parametrize("polish", ["sparse", "dense"])
def test_stage_polishes_a_perturbed_pose_and_scores_it_higher(scene, polish):
    model, sc, renderer = scene
    obs = Observation.of(sc.rgb, sc.depth, sc.K)
    stage = Stage(model, StageConfig(use_refiner=False, polish=polish), None, renderer)
    off = make_T(rotvec_to_mat([0.06, -0.04, 0.03]) @ sc.T_gt[:3, :3], sc.T_gt[:3, 3] + [0.004, -0.003, 0.005])
    raw = stage.run(obs, off, refine_iters=0, score="dense")
    assert stage.cfg.use_polish and raw.poses.shape == (1, 4, 4) and raw.scores.shape == (1,)
    assert "icp" in raw.ms and "score_dense" in raw.ms
    unpolished = Stage(model, StageConfig(use_refiner=False, use_polish=False), None, renderer).run(obs, off)
    assert np.allclose(unpolished.poses[0], off)             # polish off: the pose goes through untouched
    assert raw.scores[0] > unpolished.scores[0]
    assert rotation_error_deg(raw.poses[0][:3, :3], sc.T_gt[:3, :3]) < rotation_error_deg(off[:3, :3],
                                                                                          sc.T_gt[:3, :3])


def test_refiner_switch_lives_in_the_config(scene):
    from tracker.stage.refiner import Refiner
    model, sc, renderer = scene
    refiner = Refiner(renderer=renderer)
    off = Stage(model, StageConfig(use_refiner=False, use_polish=False), refiner, renderer)
    on = Stage(model, StageConfig(use_refiner=True, use_polish=False), refiner, renderer)
    obs = Observation.of(sc.rgb, sc.depth, sc.K)
    T0 = make_T(rotvec_to_mat([0.1, 0.0, 0.05]) @ sc.T_gt[:3, :3], sc.T_gt[:3, 3])
    assert np.allclose(off.run(obs, T0, refine_iters=2, score=None).poses[0], T0)   # given, but switched off
    res = on.run(obs, T0, refine_iters=2, score=None)
    assert not np.allclose(res.poses[0], T0) and "refine" in res.ms


def test_sparse_score_is_rechecked_densely_near_a_threshold(scene):
    model, sc, renderer = scene
    stage = Stage(model, StageConfig(use_refiner=False), None, renderer)
    obs = Observation.of(sc.rgb, sc.depth, sc.K)
    s = float(stage.score(obs, sc.T_gt, dense=False)[0])
    n = stage.counts["dense"]
    assert float(stage.score(obs, sc.T_gt, dense=False, near=(s + 0.5,), margin=0.1)[0]) == s   # far: sparse
    assert stage.counts["dense"] == n
    dense = float(stage.score(obs, sc.T_gt)[0])
    assert float(stage.score(obs, sc.T_gt, dense=False, near=(s,), margin=0.1)[0]) == dense    # near: dense
    assert stage.counts["dense"] == n + 2


def test_background_threads_give_way_while_a_frame_loop_steps():
    """A thread other than the frame loop waits at give_way() until the step ends (or max_s), the loop
    itself never does, and nothing waits when no step runs."""
    import threading
    import time
    from tracker.stage.threads import LoopGate
    gate = LoopGate(max_s=2.0)
    gate.give_way()                                   # no step: returns at once
    done = []

    def background():
        gate.give_way()
        done.append(time.perf_counter())

    with gate.step():
        with gate.step():                             # reentrant
            gate.give_way()                           # the loop's own thread goes on
        th = threading.Thread(target=background)
        th.start()
        time.sleep(0.2)
        assert not done                               # still inside the step: the thread waits
        t_end = time.perf_counter()
    th.join(5)
    assert done and done[0] >= t_end and gate.waited_s > 0
    short = LoopGate(max_s=0.05)
    with short.step():
        th = threading.Thread(target=short.give_way)
        th.start()
        th.join(1.0)
        assert not th.is_alive()                      # a step that runs long never holds a thread for good


def test_dense_score_does_not_expect_the_part_beyond_the_image_edge(scene):
    """An object mostly out of the image at its true pose scores about as it does in full view, densely as
    sparsely: the part past the edge is neither seen nor expected (it used to halve the dense visibility and
    send such frames to a refiner retry the sparse score did not ask for)."""
    model, sc, renderer = scene
    stage = Stage(model, StageConfig(use_refiner=False), None, renderer)
    full = float(stage.score(Observation.of(sc.rgb, sc.depth, sc.K), sc.T_gt)[0])
    c = sc.T_gt[:3, 3]
    u = int(round(sc.K[0, 0] * (c[0] + 0.2 * model.diameter) / c[2] + sc.K[0, 2]))   # most of it cut off
    K = sc.K.copy()
    K[0, 2] -= u
    obs = Observation.of(np.ascontiguousarray(sc.rgb[:, u:]), np.ascontiguousarray(sc.depth[:, u:]), K)
    dense, sparse = float(stage.score(obs, sc.T_gt)[0]), float(stage.score(obs, sc.T_gt, dense=False)[0])
    assert full > 0.6 and dense > 0.85 * full and dense > sparse - 0.1   # was 0.43 against 0.70 sparse


def test_an_occluder_in_front_is_excused_only_where_the_depth_shows_it():
    """Half hidden behind a hand in front, the object at its true pose keeps a high occluded confidence,
    densely and sparsely alike, where the plain score counts the hidden half against it; a pose behind the
    surface the depth shows (the object pushed back along the ray, or behind a wall in front of it all) is
    excused nothing: the floor leaves it without a consistent pixel."""
    renderer = Renderer()
    mesh = textured_shape("box", HELDOUT_SEED0)
    model = ObjectModel("box", mesh)
    sc = make_scene(mesh, np.random.default_rng(5), renderer, occlusion=(0.55, 0.65))
    stage = Stage(model, StageConfig(use_refiner=False), None, renderer)
    obs = Observation.of(sc.rgb, sc.depth, sc.K)
    plain, occluded = (float(x[0]) for x in stage.dense_pair(obs, sc.T_gt[None]))
    sparse = float(stage.score(obs, sc.T_gt, dense=False, occluded=True)[0])
    assert plain < 0.75 and occluded > 0.85 and abs(sparse - occluded) < 0.1
    c = sc.T_gt[:3, 3]
    behind = sc.T_gt.copy()
    behind[:3, 3] = c * (1 + 0.5 * model.diameter / np.linalg.norm(c))
    wall = Observation.of(sc.rgb, np.where(sc.depth > 0, np.minimum(sc.depth, c[2] - 0.1), 0).astype(np.float32), sc.K)
    for o, T in ((obs, behind), (wall, sc.T_gt)):
        assert float(stage.dense_pair(o, T[None])[1][0]) < 0.05
        assert float(stage.score(o, T, dense=False, occluded=True)[0]) < 0.05


def test_dense_score_judges_colour_on_a_sliver_at_the_image_edge(scene):
    """With a fifth of the object in the image, the dense score's crop is cut to the image, so the part in view
    keeps enough pixels for the colour term (on the whole object's crop it had ~150 px and no colour: 0.67)."""
    from tracker.stage.score import score_poses
    model, sc, renderer = scene
    c = sc.T_gt[:3, 3]
    u = int(round(sc.K[0, 0] * (c[0] + 0.3 * model.diameter) / c[2] + sc.K[0, 2]))
    K = sc.K.copy()
    K[0, 2] -= u
    s = score_poses(model, np.ascontiguousarray(sc.rgb[:, u:]), np.ascontiguousarray(sc.depth[:, u:]), K, sc.T_gt,
                    renderer=renderer)[0]
    assert s.colour > 0.6 and s.confidence > 0.85


@pytest.mark.parametrize("seed", [4, 11])
def test_dense_polish_holds_the_true_pose_beside_an_occluding_hand(seed):
    """A hand in front covers ~30% of a textured, nearly symmetric object: the photometric term must skip
    its pixels (their depth is in front of the render) and fit the shading's gain, or it turns the object
    about its axis (5-9 degrees from the true pose before the occluder test)."""
    from tracker.stage.icp import icp
    renderer = Renderer()
    mesh = textured_shape("superquadric", HELDOUT_SEED0 + 1)
    model = ObjectModel("sq", mesh)
    sc = make_scene(mesh, np.random.default_rng(seed), renderer)
    assert 0.25 <= sc.occlusion <= 0.4
    T = icp(model, sc.depth, sc.K, sc.T_gt, renderer=renderer, rgb=sc.rgb).T
    assert rotation_error_deg(T[:3, :3], sc.T_gt[:3, :3]) < 3.0
    assert np.linalg.norm(T[:3, 3] - sc.T_gt[:3, 3]) < 0.002
