"""Tracking end to end on short synthetic sequences: accuracy, loss and recovery, bad frames."""
import json
import logging
import time

import numpy as np
import pytest

from devices import Frame, open_source
from tracker.model.object_model import ObjectModel, load_mesh
from tracker.sim.synthetic import SimSpec, generate
from tracker.track.tracker import Tracker, TrackerConfig
from tracker.core.types import Observation, TrackState


def _model(rec):
    meta = json.loads((rec / "meta.json").read_text())
    name = next(iter(meta["objects"]))
    return name, ObjectModel(name, load_mesh(rec / "object.glb", units="m"))


USE_REFINER = TrackerConfig().use_refiner  # follow the shipped default


def _after_gt_init(tr, src, name):
    """The frames of src after the first, on which tracker tr is started at the object's GT pose."""
    for f in src:
        if tr.T is None:
            tr.init(f.gt[name], f.stamp_ns)
            continue
        yield f


def _refiner():
    from tracker.stage.refiner import Refiner
    return Refiner()


@pytest.fixture(scope="module")
def occlusion_sequence(tmp_path_factory):
    # hand=0: the full occlusion is the board; re-acquisition after the realistic simulator's hand cover
    # (recovered after 24 frames by this tracker) is issue 13's tracker part
    spec = SimSpec(object="shape:box:5", frames=60, width=320, height=240, fx=300.0, profile="smooth",
                   occluders=0, full_occlusion=15, seed=4, hand=0)
    return generate(spec, tmp_path_factory.mktemp("occ") / "rec")


@pytest.fixture(scope="module")
def box_sequence(tmp_path_factory):
    spec = SimSpec(object="shape:superquadric:2", frames=30, width=320, height=240, fx=300.0, profile="smooth",
                   occluders=1, seed=2)
    return generate(spec, tmp_path_factory.mktemp("box") / "rec")


def test_tracks_a_short_sequence_within_tolerance(box_sequence):
    short_sequence = box_sequence
    name, model = _model(short_sequence)
    tr = Tracker(model, _refiner(), TrackerConfig(use_refiner=USE_REFINER))
    pts = model.sample_points(500)
    errs = []
    with open_source(f"replay:{short_sequence}") as src:
        for f in _after_gt_init(tr, src, name):
            est = tr.step(f)
            T = f.gt[name]
            errs.append(np.linalg.norm((pts @ est.T_cam_obj[:3, :3].T + est.T_cam_obj[:3, 3]) -
                                       (pts @ T[:3, :3].T + T[:3, 3]), axis=1).mean())
            assert est.T_cam_obj.dtype == np.float64 and est.stamp_ns == f.stamp_ns
    assert np.median(errs) < 0.05 * model.diameter
    assert tr.state == TrackState.TRACKING


def test_loss_is_detected_and_recovered(occlusion_sequence, caplog):
    name, model = _model(occlusion_sequence)
    meta = json.loads((occlusion_sequence / "meta.json").read_text())
    occ_start, occ_stop = meta["full_occlusion"][0]
    tr = Tracker(model, _refiner(), TrackerConfig(use_refiner=USE_REFINER))
    states = {}
    with (caplog.at_level(logging.INFO, logger="tracker.track.tracker"),
          open_source(f"replay:{occlusion_sequence}") as src):
        for f in _after_gt_init(tr, src, name):
            est = tr.step(f)
            states[f.index] = est
            # offline evaluation: let the recovery worker finish its search before the next frame (the
            # live loop never waits; the bench measures that at the camera rate)
            tr.wait_recovery()
    tr.close()
    # the occluder slides in over a few frames; a frame that shows no depth that could judge the pose holds
    # the prediction, so LOST comes lost_frames frames into the full cover
    hidden = [i for i in range(occ_start + 2 + tr.cfg.lost_frames, occ_stop - 4)]
    assert all(states[i].state == TrackState.LOST for i in hidden), "a fully hidden object must be LOST"
    visible_again = occ_stop
    back = [i for i in range(visible_again, visible_again + 10) if states[i].state == TrackState.TRACKING]
    assert back, "the tracker must re-acquire within 10 frames of reappearance"
    with open_source(f"replay:{occlusion_sequence}:{back[0]}:{back[0] + 1}") as src:
        gt = next(iter(src)).gt[name]
    assert np.linalg.norm(states[back[0]].T_cam_obj[:3, 3] - gt[:3, 3]) < 0.1 * model.diameter
    # one log line per state change, not one per frame
    changes = [r for r in caplog.records if "->" in r.getMessage()]
    assert 2 <= len(changes) <= 6
    assert tr.stats.losses >= 1 and tr.stats.recoveries >= 1


def test_bad_frames_are_counted_not_fatal(short_sequence):
    name, model = _model(short_sequence)
    tr = Tracker(model, None, TrackerConfig(use_refiner=False))
    with open_source(f"replay:{short_sequence}") as src:
        frames = list(src)[:6]
    tr.init(frames[0].gt[name], frames[0].stamp_ns)
    zero = Frame(frames[1].rgb, np.zeros_like(frames[1].depth), frames[1].intrinsics, frames[1].stamp_ns, 1)
    nan = Frame(frames[2].rgb, np.full_like(frames[2].depth, np.nan), frames[2].intrinsics, frames[2].stamp_ns, 2)
    e1, e2 = tr.step(zero), tr.step(nan)
    assert e1.confidence == 0 and e2.confidence == 0 and tr.stats.bad_frames == 2
    for f in frames[3:]:
        est = tr.step(f)
    assert est.state == TrackState.TRACKING and est.confidence > 0.3


def test_point_to_plane_with_extra_rows_recovers_a_known_twist():
    from tracker.core.geometry import rotvec_to_mat
    from tracker.stage.icp import point_to_plane_step
    rng = np.random.default_rng(0)
    p = rng.normal(size=(200, 3))
    n = rng.normal(size=(200, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    w_true, tau = np.array([0.01, -0.02, 0.015]), np.array([0.003, 0.001, -0.002])
    q = p @ rotvec_to_mat(w_true).T + tau
    xi = point_to_plane_step(p, q, n, np.ones(len(p)))
    assert np.allclose(xi[:3], w_true, atol=1e-3) and np.allclose(xi[3:], tau, atol=1e-3)


@pytest.mark.parametrize("recovery", ["inline", "worker"])
def test_refiner_retry_pulls_in_a_coarse_prediction(box_sequence, recovery):
    """Inline the retry frame keeps the better pose; with the workers on, a retry of a frame that is not
    lost (scores above hard_conf) runs off the loop and the next frame starts from its pose."""
    from dataclasses import replace
    from tracker.bench._scenes import perturb
    from tracker.eval.metrics import add
    name, model = _model(box_sequence)
    # this shape is a body of revolution and the prediction is 20 deg off about every axis: by default the stage
    # drops the refiner's turn about the axis (tracker.refiner_spin), which leaves 0.046 d; the retry itself is
    # what is tested here
    cfg = TrackerConfig(use_refiner=True, retry_conf=1.01, twin_every=0, recovery=recovery, refiner_spin=True)
    with open_source(f"replay:{box_sequence}:0:2") as src:
        f0, f1 = list(src)
    rng = np.random.default_rng(5)
    with Tracker(model, _refiner(), cfg) as tr:        # retry_conf > 1: every frame retries
        # the polish alone leaves this one 0.04 d off (confidence 0.7); the refiner, then the polish: 0.01 d
        tr.init(perturb(rng, f1.gt[name], 20.0, 0.25 * model.diameter, exact=True), f0.stamp_ns)
        est = tr.step(f1)
        if recovery == "worker":
            assert tr.stats.background_retries == 1 and tr.wait_background()
            est = tr.step(replace(f1, index=2))      # the same stamp: no motion since, the retry's pose
            assert tr.stats.retry_corrections >= 1
        assert tr.stats.refiner_retries >= 1
        assert add(est.T_cam_obj, f1.gt[name], model.sample_points(500)) < 0.025 * model.diameter


def test_lost_frames_never_wait_for_the_recovery_search(occlusion_sequence):
    """While the worker is stuck in a search, LOST frames keep coming back with the last believed pose."""
    import threading
    name, model = _model(occlusion_sequence)
    meta = json.loads((occlusion_sequence / "meta.json").read_text())
    occ_start, _ = meta["full_occlusion"][0]
    tr = Tracker(model, None, TrackerConfig(use_refiner=False))
    gate, entered = threading.Event(), threading.Event()
    real = tr._search

    def stuck(job, stop, hint_mask=None, newer=None):
        entered.set()
        gate.wait(30)
        return real(job, stop, newer=newer)
    tr._search = stuck
    with open_source(f"replay:{occlusion_sequence}") as src:
        frames = list(src)
    tr.init(frames[0].gt[name], frames[0].stamp_ns)
    lost = []
    for f in frames[1:occ_start + 10]:
        est = tr.step(f)
        if est.state == TrackState.LOST:
            lost.append(est)
    assert entered.wait(10) and len(lost) >= 3, "the worker must have been handed a frame"
    assert not tr._worker.idle()                   # still searching...
    assert all(np.array_equal(e.T_cam_obj, tr.T) for e in lost)   # ...while LOST went out with the last pose
    gate.set()
    tr.close()
    assert not any(t.name.startswith("any6d-recovery") for t in threading.enumerate())


def test_worker_results_never_land_on_another_loss():
    import threading
    from tracker.track.recovery import Job, RecoveryWorker, Result
    seen = []

    def search(job, stop, newer=None):
        seen.append(job.index)
        return Result(job.generation, job.T_last, 0.9, job.stamp_ns, job.index, 1, 0.0)
    w = RecoveryWorker(search)
    obs = Observation(np.zeros((4, 4, 3), np.uint8), np.zeros((4, 4), np.float32), np.eye(3))
    job = Job(1, obs, 0, 7, np.eye(4), None, 0.0, 1)
    w.submit(job)
    assert w.wait_idle(10) and seen == [7]
    assert w.poll(2) is None          # a newer loss: the result is stale...
    assert w.poll(1) is None          # ...and was dropped, not kept for later
    w.submit(job)
    assert w.wait_idle(10) and w.poll(1).index == 7
    # only the newest of several pending frames is searched
    gate = threading.Event()
    w2 = RecoveryWorker(lambda j, s, newer=None: (gate.wait(10), seen.append(j.index), None)[-1])
    for i in (10, 11, 12, 13):
        w2.submit(Job(1, obs, i, i, np.eye(4), None, 0.0, i))
        if i == 10:
            time.sleep(0.2)           # let the first one start
    gate.set()
    assert w2.wait_idle(10) and seen[-2:] == [10, 13]
    w.close()
    w2.close()
    assert not w.alive and not w2.alive


def test_prediction_uses_the_stamps_so_a_dropped_frame_keeps_the_motion(box_sequence):
    from tracker.core.geometry import make_T
    _, model = _model(box_sequence)
    tr = Tracker(model, None, TrackerConfig(use_refiner=False, velocity_damping=1.0))
    T0 = make_T(np.eye(3), [0.0, 0.0, 0.6])
    step = make_T(np.eye(3), [0.01, 0.0, 0.0])     # 1 cm per 33 ms frame
    dt = 33_333_333
    tr.init(T0, 0)
    tr._accept(step @ T0, dt)
    # the next frame was dropped: two frame intervals to the one that arrives
    pred = tr._predict(3 * dt)
    assert np.allclose(pred[:3, 3], [0.03, 0.0, 0.6], atol=1e-6)
    assert np.allclose(tr._predict(2 * dt)[:3, 3], [0.02, 0.0, 0.6], atol=1e-6)


def test_sparse_polish_and_score_on_a_frame(box_sequence):
    from tracker.bench._scenes import perturb
    from tracker.eval.metrics import add
    from tracker.stage.score import score_poses
    from tracker.stage.sparse import sparse_polish, sparse_score, view_sphere
    name, model = _model(box_sequence)
    vs = view_sphere(model)
    assert vs.pts.shape[1] >= 100 and len(vs.dirs) >= 100
    with open_source(f"replay:{box_sequence}:5:6") as src:
        f = next(iter(src))
    K, gt = f.intrinsics.K, f.gt[name]
    pts = model.sample_points(500)
    rng = np.random.default_rng(1)
    T0 = perturb(rng, gt, 6.0, 0.1 * model.diameter, exact=True)
    T = sparse_polish(model, f.depth, K, T0, rgb=f.rgb, vs=vs, iterations=10).T   # a wide start: more steps
    assert add(T, gt, pts) < 0.3 * add(T0, gt, pts) and add(T, gt, pts) < 0.03 * model.diameter
    good = sparse_score(model, f.rgb, f.depth, K, T, vs=vs).confidence
    far = perturb(rng, gt, 40.0, 0.5 * model.diameter, exact=True)
    bad = sparse_score(model, f.rgb, f.depth, K, far, vs=vs).confidence
    dense_good = score_poses(model, f.rgb, f.depth, K, T)[0].confidence
    assert good > 0.5 and bad < 0.15 and abs(good - dense_good) < 0.15


def test_depth_screen_ranks_the_true_pose_among_many_rotations(box_sequence):
    from tracker.core.geometry import make_T, viewpoint_rotations
    from tracker.stage.sparse import view_sphere
    from tracker.track.recovery import depth_screen
    name, model = _model(box_sequence)
    with open_source(f"replay:{box_sequence}:5:6") as src:
        f = next(iter(src))
    gt = f.gt[name]
    H = np.stack([gt] + [make_T(R, gt[:3, 3]) for R in viewpoint_rotations(20, 4)] +
                 [make_T(gt[:3, :3], gt[:3, 3] + [0.0, 0.0, 0.5]), make_T(gt[:3, :3], [5.0, 0.0, 1.0])])
    s = depth_screen(view_sphere(model), H, f.depth, f.intrinsics.K, 0.1 * model.diameter)
    assert s.shape == (len(H),) and np.all((s >= 0) & (s <= 1))
    assert s[0] > 0.8 and np.sum(s > s[0]) <= 4     # the truth is near the top of 81 rotations...
    assert s[-2] < 0.2 and s[-1] == 0               # ...a pose in free space and one outside the image are not




def test_depth_screen_excuses_an_occluder_and_misses_a_print_that_is_not_there(box_sequence):
    """The true pose of a box half under a gripper scored below wrong poses that slid it out onto the table (the
    gripper's points counted against its coverage), and below poses that laid its printed face on the plain table,
    whose faint texture the grey-level correlation matched as well as a print (it is blind to the gain)."""
    from tracker.stage.sparse import view_sphere
    from tracker.track.recovery import depth_screen
    name, model = _model(box_sequence)
    with open_source(f"replay:{box_sequence}:5:6") as src:
        f = next(iter(src))
    gt, K, vs, tau = f.gt[name], f.intrinsics.K, view_sphere(model), 0.1 * model.diameter
    assert vs.textured
    full = depth_screen(vs, gt[None], f.depth, K, tau, rgb=f.rgb)[0]
    m = f.mask & (f.depth > 0)
    right = m.copy()
    right[:, : int(np.median(np.nonzero(m.any(0))[0]))] = False
    gripped = np.where(right, f.depth - 0.08, f.depth).astype(np.float32)   # a gripper 8 cm in front of half of it
    half = depth_screen(vs, gt[None], gripped, K, tau, rgb=f.rgb)[0]
    # the print at a seventh of its contrast (true poses: half or more): a plain surface with a faint match
    faint = np.clip(128 + 0.15 * (f.rgb.astype(float) - f.rgb[m].mean()), 0, 255).astype(np.uint8)
    faded = depth_screen(vs, gt[None], f.depth, K, tau, rgb=faint)[0]
    assert full > 0.6 and half > 0.85 * full
    assert faded < 0.75 * full   # the correlation alone gave both the same


def test_reacquisition_colour_check_tells_the_model_from_a_surface_of_other_colours(box_sequence):
    from tracker.stage.sparse import view_sphere
    from tracker.track.recovery import chroma_agreement
    name, model = _model(box_sequence)
    with open_source(f"replay:{box_sequence}:5:6") as src:
        f = next(iter(src))
    gt, K, vs, tau = f.gt[name], f.intrinsics.K, view_sphere(model), 0.05 * model.diameter
    right = chroma_agreement(vs, gt, f.rgb, f.depth, K, tau)
    darker = chroma_agreement(vs, gt, (f.rgb * 0.6).astype(np.uint8), f.depth, K, tau)   # exposure drift
    recoloured = chroma_agreement(vs, gt, np.ascontiguousarray(f.rgb[..., ::-1]), f.depth, K, tau)
    hidden = chroma_agreement(vs, gt, f.rgb, np.where(f.depth > 0, f.depth - 0.1, 0).astype(np.float32), K, tau)
    assert right > 0.4 and darker > 0.4   # the default threshold is 0.35
    assert recoloured < 0.5 * right and hidden == 0.0   # other colours; nothing where the depth puts the surface


def test_reacquisition_colour_check_survives_sensor_noise_on_a_dark_print(tmp_path):
    """The demo's blob (a dark, finely printed shape) at its true pose on the realistic sensor: one pixel's
    noise moves a dark colour's chromaticity past the tolerance (0.27 of the points agreed before the
    check took 3 x 3 means), so correct re-acquisitions were refused at the default bar (0.25)."""
    from tracker.stage.sparse import view_sphere
    from tracker.track.recovery import chroma_agreement
    rec = generate(SimSpec(object="shape:blob:5", frames=3, profile="smooth", occluders=0, seed=2), tmp_path / "rec")
    name, model = _model(rec)
    with open_source(f"replay:{rec}:1:2") as src:
        f = next(iter(src))
    gt, K, vs, tau = f.gt[name], f.intrinsics.K, view_sphere(model), 0.05 * model.diameter
    right = chroma_agreement(vs, gt, f.rgb, f.depth, K, tau)
    recoloured = chroma_agreement(vs, gt, np.ascontiguousarray(f.rgb[..., ::-1]), f.depth, K, tau)
    assert right > 0.35 and recoloured < 0.05


def test_cancel_stops_the_running_search():
    """A re-acquisition cancels the worker: a search still running must give up, not take the CPU on."""
    import threading
    from tracker.track.recovery import Job, RecoveryWorker, Result
    started, gave_up = threading.Event(), threading.Event()

    def search(job, stop, newer=None):
        started.set()
        if stop.wait(10):
            gave_up.set()
            return None
        return Result(job.generation, job.T_last, 0.9, job.stamp_ns, job.index, 1, 0.0)
    w = RecoveryWorker(search)
    obs = Observation(np.zeros((4, 4, 3), np.uint8), np.zeros((4, 4), np.float32), np.eye(3))
    w.submit(Job(1, obs, 0, 3, np.eye(4), None, 0.0, 1))
    assert started.wait(10)
    t = time.perf_counter()
    w.cancel()
    assert gave_up.wait(5) and time.perf_counter() - t < 1.0 and w.wait_idle(5)
    assert w.poll(1) is None
    started.clear()
    gave_up.clear()
    w.submit(Job(2, obs, 0, 4, np.eye(4), None, 0.0, 1))   # the next search runs with the stop flag clear
    assert started.wait(10) and not gave_up.wait(0.2)
    w.close()
    assert not w.alive and gave_up.is_set()


def _frame(rec, i=5):
    with open_source(f"replay:{rec}:{i}:{i + 1}") as src:
        return next(iter(src))


def test_hypotheses_off_the_surface_are_aligned_onto_it(box_sequence):
    """A centre guessed from a front surface is off along the ray and across it: depth_snap slides a pose
    along its ray onto the observed depth, align_translation also moves it across; both vectorised."""
    from tracker.stage.sparse import view_sphere
    from tracker.track.recovery import align_translation, depth_snap
    name, model = _model(box_sequence)
    f = _frame(box_sequence)
    gt, K, vs, d = f.gt[name], f.intrinsics.K, view_sphere(model), model.diameter
    ray = gt[:3, 3] / np.linalg.norm(gt[:3, 3])
    side = np.cross(ray, [0.0, 1.0, 0.0])
    side /= np.linalg.norm(side)
    along, across = gt.copy(), gt.copy()
    along[:3, 3] -= 0.3 * d * ray
    across[:3, 3] += -0.25 * d * ray + 0.12 * d * side
    err = lambda H: np.linalg.norm(H[:, :3, 3] - gt[:3, 3], axis=1) / d   # noqa: E731
    snapped = depth_snap(vs, np.stack([along, gt]), f.depth, K, 0.6 * d)
    assert err(snapped)[0] < 0.06 and err(snapped)[1] < 0.03   # onto the surface; the truth stays put
    aligned = align_translation(vs, np.stack([across, gt]), f.depth, K, 0.1 * d, step=0.1 * d)
    assert err(aligned)[0] < 0.06 and err(aligned)[1] < 0.03


def test_batched_triage_polish_matches_one_pose_at_a_time(box_sequence):
    from tracker.core.geometry import make_T, random_rotation
    from tracker.stage.sparse import SparseConfig, sparse_polish, sparse_polish_many, view_sphere
    name, model = _model(box_sequence)
    f = _frame(box_sequence)
    gt, K, vs, d = f.gt[name], f.intrinsics.K, view_sphere(model), model.diameter
    rng = np.random.default_rng(3)
    H = np.stack([make_T(random_rotation(rng, np.radians(8)) @ gt[:3, :3], gt[:3, 3] + rng.normal(size=3) * 0.02 * d)
                  for _ in range(6)])
    one = np.stack([sparse_polish(model, f.depth, K, h, SparseConfig(), vs=vs, iterations=3, points=100).T
                    for h in H])
    many = sparse_polish_many(model, f.depth, K, H, SparseConfig(), vs=vs, iterations=3, points=100)
    assert many.shape == H.shape
    assert np.abs(many[:, :3, 3] - one[:, :3, 3]).max() < 1e-6    # the same Gauss-Newton without texture
    before = np.linalg.norm(H[:, :3, 3] - gt[:3, 3], axis=1)
    after = np.linalg.norm(many[:, :3, 3] - gt[:3, 3], axis=1)
    assert np.median(after) < 0.6 * np.median(before)


def test_depth_evidence_tells_an_unjudgeable_frame_from_a_wrong_pose(box_sequence):
    """A stereo shadow or an occluder leaves no depth that could judge the pose: evidence near 0; a pose in
    front of the background has evidence (the background seen behind it contradicts it)."""
    from tracker.stage.sparse import view_sphere
    from tracker.track.recovery import depth_evidence
    name, model = _model(box_sequence)
    f = _frame(box_sequence)
    gt, K, vs = f.gt[name], f.intrinsics.K, view_sphere(model)
    tau = 0.03 * model.diameter
    blank = np.where(f.mask, 0.0, f.depth).astype(np.float32)          # the object's depth shadowed away
    occluded = np.where(f.mask, 0.2, f.depth).astype(np.float32)       # something close in front of it
    floating = gt.copy()
    floating[2, 3] -= 0.3 * model.diameter
    assert depth_evidence(vs, gt, f.depth, K, tau) > 0.8
    assert depth_evidence(vs, gt, blank, K, tau) < 0.2 and depth_evidence(vs, gt, occluded, K, tau) < 0.2
    assert depth_evidence(vs, floating, f.depth, K, tau) > 0.8


def test_a_quick_search_does_not_hide_a_wide_ones_better_result():
    from tracker.track.recovery import Job, RecoveryWorker, Result
    conf = {1: 0.6, 2: 0.0}
    w = RecoveryWorker(lambda j, s, newer=None: Result(j.generation, np.eye(4), conf[j.index], 0, j.index, 1, 0.0))
    obs = Observation(np.zeros((4, 4, 3), np.uint8), np.zeros((4, 4), np.float32), np.eye(3))
    for i in (1, 2):   # both end before the frame loop polls
        w.submit(Job(1, obs, 0, i, np.eye(4), None, 0.0, i))
        assert w.wait_idle(10)
    assert w.poll(1).index == 1
    w.close()


def test_a_found_pose_follows_at_most_recovery_follow_max_newer_frames(box_sequence):
    """A search that found the object follows it onto the newest frames handed over since, but stops after
    recovery_follow_max of them: when every follow takes a frame's time, new frames keep coming and the chase
    would never hand the pose to the loop."""
    from tracker.track.recovery import Job
    name, model = _model(box_sequence)
    cfg = TrackerConfig(use_refiner=USE_REFINER, recovery="inline", recovery_follow_max=2)
    tr = Tracker(model, _refiner() if USE_REFINER else None, cfg)
    frames = {i: _frame(box_sequence, i) for i in (5, 6)}
    obs = {i: Observation.of(f.rgb, f.depth, f.intrinsics.K) for i, f in frames.items()}
    job = Job(1, obs[5], frames[5].stamp_ns, 5, frames[5].gt[name], None, 0.0, 1)
    handed = []

    def newer():   # a camera faster than the follows: there is always a newer frame
        handed.append(len(handed))
        return Job(1, obs[6], frames[6].stamp_ns, 100 + len(handed), frames[6].gt[name], None, 0.0, 1)
    res = tr._search(job, None, newer=newer)
    tr.close()
    assert res.confidence >= cfg.reacquire_conf
    assert len(handed) == 2 and res.index == 102   # followed onto the second newer frame, then handed over
    assert np.linalg.norm(res.T[:3, 3] - frames[6].gt[name][:3, 3]) < 0.05 * model.diameter


def test_a_colour_region_takes_its_depth_from_the_model_coloured_pixels():
    """A red-and-green object half behind a skin-coloured hand that is nearer the camera: the colour region
    lies on the object, at the object's depth, not at the hand's (which put the centre 7 cm off the soup can)."""
    from tracker.track.recovery import Appearance, colour_regions
    rng = np.random.default_rng(0)
    h, w = 240, 320
    rgb = np.full((h, w, 3), (90, 90, 200), np.uint8)                 # a blue table...
    rgb = np.clip(rgb + rng.normal(0, 4, rgb.shape), 0, 255).astype(np.uint8)
    depth = np.full((h, w), 0.9, np.float32)
    obj = np.zeros((h, w), bool)
    obj[90:150, 120:180] = True
    stripes = (np.arange(w)[None, :] // 6) % 2 == 0
    rgb[obj & stripes] = (220, 30, 30)
    rgb[obj & ~stripes] = (30, 200, 40)
    depth[obj] = 0.6
    hand = np.zeros((h, w), bool)
    hand[80:160, 100:150] = True                                       # ...and the hand over half the object
    rgb[hand] = (200, 120, 80)
    depth[hand] = 0.45
    app = Appearance.from_rgb(np.array([[220, 30, 30], [30, 200, 40]] * 50, float))
    u, v, _, z = colour_regions(rgb, depth, app, obj_px=60)[0]
    assert 145 <= u <= 185 and 85 <= v <= 155
    assert abs(z - 0.6) < 0.01


def test_observed_colours_are_the_cameras_and_leave_out_a_hand_in_front():
    """The colours the search's appearance is made of are the image's at the model's depth-confirmed surface: the
    camera's tint of the albedo, never a nearer hand's, which the depth shows in front."""
    import trimesh
    from tracker.core.geometry import make_T
    from tracker.stage.render import Renderer
    from tracker.stage.sparse import SparseConfig, view_sphere
    from tracker.track.recovery import observed_colours
    K = np.array([[300.0, 0, 159.5], [0, 300.0, 119.5], [0, 0, 1]])
    box = trimesh.creation.box((0.08, 0.08, 0.08)).subdivide().subdivide().subdivide()
    red = np.floor(box.vertices[:, 0] / 0.02) % 2 == 0
    box.visual = trimesh.visual.ColorVisuals(box, vertex_colors=np.where(red[:, None], [220, 40, 40, 255],
                                                                           [40, 60, 220, 255]).astype(np.uint8))
    model = ObjectModel("box", box)
    renderer = Renderer(threads=1)
    T = make_T(np.eye(3), [0.0, 0.0, 0.5])
    r = renderer.render(model.mesh, T, K, size=(320, 240), image_size=(320, 240))
    depth = np.where(r.depth[0] > 0, r.depth[0], 1.0).astype(np.float32)
    rgb = np.clip(r.rgb[0].astype(float) * [0.7, 1.0, 1.3], 0, 255).astype(np.uint8)   # the camera's white balance
    rgb[r.depth[0] <= 0] = (120, 120, 120)
    hand = np.zeros(depth.shape, bool)
    hand[:, :160] = True                                  # a hand 10 cm in front covers the left half
    rgb[hand], depth[hand] = (200, 150, 110), 0.4
    vs = view_sphere(model, SparseConfig(), renderer)
    px = observed_colours(vs, T, rgb, depth, K, tau=0.01)
    assert len(px) >= 20
    assert not np.any(np.all(px == (200, 150, 110), axis=1))   # nothing of the hand
    assert not np.any(np.all(px == (120, 120, 120), axis=1))   # ...nor of the background
    assert np.all(px[:, 1] < 100)                              # red, blue and their blend at the stripes' edges
    assert px[:, 2].max() == 255 and px[:, 0].max() < 200      # ...as the camera's tint shows them


def test_the_search_looks_for_the_colours_the_camera_showed(tmp_path):
    """After confidently tracked frames the tracker's appearance is made of the observed colours, and a colour
    region from it lies on the object."""
    from tracker.track.recovery import colour_regions
    spec = SimSpec(object="shape:box:5", frames=24, width=320, height=240, fx=300.0, profile="smooth",
                   occluders=0, seed=4, hand=0)
    rec = generate(spec, tmp_path / "rec")
    name, model = _model(rec)
    cfg = TrackerConfig(use_refiner=USE_REFINER, appearance_every=2, appearance_min_points=100)
    tr = Tracker(model, _refiner() if USE_REFINER else None, cfg)
    rendered = tr._appearance
    with open_source(f"replay:{rec}") as src:
        for f in _after_gt_init(tr, src, name):
            tr.step(f)
            last = f
    tr.close()
    assert tr.state == TrackState.TRACKING and tr._appearance is not rendered
    obj_px = model.diameter * 300.0 / last.gt[name][2, 3]
    u, v, _, _ = colour_regions(last.rgb, last.depth, tr._appearance, obj_px)[0]
    ys, xs = np.nonzero(last.mask)
    assert xs.min() - 5 <= u <= xs.max() + 5 and ys.min() - 5 <= v <= ys.max() + 5


def _gate_scene(R_true=None):
    """A fused model of a striped box whose +z side was never observed (one camera saw its -z face), and a
    frame of the real box turned to show that side (or by R_true), beside a cylinder (a distractor of about its
    size) in front of a wall: (model, frame's Observation, true pose, distractor centre)."""
    import trimesh
    from tracker.core.geometry import make_T, rotvec_to_mat
    from tracker.stage.render import Renderer
    from tracker.track.fusion import TsdfMap
    K = np.array([[300.0, 0, 159.5], [0, 300.0, 119.5], [0, 0, 1]])
    true = trimesh.creation.box((0.06, 0.1, 0.14)).subdivide().subdivide().subdivide()
    stripes = np.where((np.floor(true.vertices[:, 1] / 0.02) % 2 == 0)[:, None], [230, 60, 40, 255], [40, 80, 220, 255])
    true.visual = trimesh.visual.ColorVisuals(true, vertex_colors=stripes.astype(np.uint8))
    renderer = Renderer(threads=1)
    seen_from = make_T(np.eye(3), [0.0, 0.0, 0.45])            # the anchor camera sees the -z face only
    r = renderer.render(true, seen_from, K, size=(320, 240), image_size=(320, 240))
    tsdf = TsdfMap(trimesh.creation.box((0.06, 0.1, 0.14)), prior_colours=False)
    tsdf.integrate(r.depth[0], r.rgb[0], K, seen_from, r.depth[0] > 0)
    model = ObjectModel("box", tsdf.mesh())
    if R_true is None:
        R_true = rotvec_to_mat([0.0, np.radians(160), 0.0]) @ rotvec_to_mat([0.3, 0.0, 0.0])
    T_true = make_T(R_true, [-0.05, 0.0, 0.5])
    cyl = trimesh.creation.cylinder(radius=0.035, height=0.13)
    cyl.visual = trimesh.visual.ColorVisuals(cyl, vertex_colors=np.tile([200, 170, 150, 255], (len(cyl.vertices), 1)))
    centre = np.array([0.1, 0.0, 0.5])
    wall = trimesh.creation.box((3.0, 3.0, 0.01))
    depth, rgb = np.zeros((240, 320), np.float32), np.zeros((240, 320, 3), np.uint8)
    for mesh, T in ((wall, make_T(np.eye(3), [0, 0, 0.9])), (cyl, make_T(rotvec_to_mat([np.pi / 2, 0, 0]), centre)),
                    (true, T_true)):
        o = renderer.render(mesh, T, K, size=(320, 240), image_size=(320, 240))
        front = (o.depth[0] > 0) & ((o.depth[0] < depth) | (depth == 0))
        depth[front], rgb[front] = o.depth[0][front], o.rgb[0][front]
    return model, Observation.of(rgb, depth, K), T_true, centre


def test_reacquisition_clears_a_never_observed_side_on_geometry_but_not_a_distractor_or_a_twin():
    from tracker.core.geometry import make_T, rotvec_to_mat
    from tracker.track.recovery import Job
    model, obs, T_true, centre = _gate_scene()
    tr = Tracker(model, None, TrackerConfig(use_refiner=False, twin_every=0))
    assert tr.views.observed is not None and tr.views.observed.mean() < 0.9
    # lost 50 deg of turn ago, with no spin known
    job = Job(1, obs, 0, 0, make_T(rotvec_to_mat([0.0, np.radians(-50), 0.0]) @ T_true[:3, :3], T_true[:3, 3]),
              None, 1.0, 1)
    T = tr.stage.polish(obs, T_true[None], kind="sparse", colour=True)[0]
    conf = float(tr.stage.score(obs, T[None], dense=True)[0])
    ev = tr._evidence(obs, T)
    assert ev["seen"] < 0.2 and conf < tr.cfg.reacquire_conf   # the plain side cannot earn the score's colour share
    assert tr._clears(obs, T, conf, job)[0]                     # ...the geometric bar clears it
    # the box placed on the cylinder, polished: it neither traces the outline nor fits the depth
    D = tr.stage.polish(obs, make_T(T_true[:3, :3], centre + [0, 0, 0.01])[None], kind="sparse", colour=True)[0]
    assert not tr._clears(obs, D, float(tr.stage.score(obs, D[None], dense=True)[0]), job)[0]
    # the box's twin (turned half a turn about its long axis) fits as well, but the object cannot have turned there
    W = T.copy()
    W[:3, :3] = T[:3, :3] @ rotvec_to_mat([0.0, 0.0, np.pi])
    assert not tr._clears(obs, W, float(tr.stage.score(obs, W[None], dense=True)[0]), job)[0]
    # a model with the same mesh and no record of what was observed keeps the bar of a known surface
    from trimesh import Trimesh
    plain = Trimesh(model.mesh.vertices, model.mesh.faces, visual=model.mesh.visual.copy(), process=False)
    known = Tracker(ObjectModel("box", plain), None, TrackerConfig(use_refiner=False, twin_every=0))
    assert known.views.observed is None and not known._clears(obs, T, conf, job)[0]


def test_reacquisition_on_a_fused_models_colours_also_needs_the_sparse_score_and_on_geometry_not():
    from dataclasses import replace
    from tracker.core.geometry import make_T, rotvec_to_mat
    from tracker.track.recovery import Job
    # the observed, striped face toward the camera: the pose clears on its colours...
    model, obs, T_true, _ = _gate_scene(rotvec_to_mat([0.3, 0.2, 0.0]))
    tr = Tracker(model, None, TrackerConfig(use_refiner=False, twin_every=0))
    job = Job(1, obs, 0, 0, T_true.copy(), None, 1.0, 1)
    T = tr.stage.polish(obs, T_true[None], kind="sparse", colour=True)[0]
    conf = float(tr.stage.score(obs, T[None], dense=True)[0])
    ev = tr._evidence(obs, T)
    sparse = float(tr.stage.score(obs, T[None], dense=False)[0])
    assert ev["seen"] > 0.5 and conf >= tr.cfg.reacquire_conf and sparse >= tr.cfg.reacquire_sparse
    assert tr._clears(obs, T, conf, job, ev)[0]
    # ...only while the sparse score, which judges the frames after it, reaches reacquire_sparse (the mustard
    # bottle's twin passed the dense score and the colours, and had sparse 0.42)
    strict = Tracker(model, None, replace(tr.cfg, reacquire_sparse=sparse + 0.02))
    assert not strict._clears(obs, T, conf, job, ev)[0]
    # a never-observed side cleared on geometry has no colours to earn the sparse score's share: not asked
    model, obs, T_true, _ = _gate_scene()
    tr = Tracker(model, None, replace(tr.cfg, reacquire_sparse=1.0))
    job = Job(1, obs, 0, 0, make_T(rotvec_to_mat([0.0, np.radians(-50), 0.0]) @ T_true[:3, :3], T_true[:3, 3]),
              None, 1.0, 1)
    T = tr.stage.polish(obs, T_true[None], kind="sparse", colour=True)[0]
    assert tr._clears(obs, T, float(tr.stage.score(obs, T[None], dense=True)[0]), job)[0]


def test_the_turn_expected_after_a_loss_comes_from_the_spin_over_the_last_confident_frames(tmp_path):
    from tracker.core.geometry import mat_to_rotvec
    spec = SimSpec(object="shape:box:5", frames=50, width=320, height=240, fx=300.0, profile="turn",
                   occluders=0, full_occlusion=15, seed=4, hand=0)
    rec = generate(spec, tmp_path / "rec")
    name, model = _model(rec)
    tr = Tracker(model, None, TrackerConfig(use_refiner=False, recovery="inline"))

    def angle(A, B):
        return float(np.degrees(np.linalg.norm(mat_to_rotvec(A @ B.T))))
    errs, unturned = [], 0.0
    with open_source(f"replay:{rec}") as src:
        for f in _after_gt_init(tr, src, name):
            tr.step(f)
            if tr.state == TrackState.LOST:
                job = tr._job(Observation.of(f.rgb, f.depth, f.intrinsics.K), f)
                errs.append(angle(job.expected, f.gt[name][:3, :3]))
                unturned = angle(job.T_last[:3, :3], f.gt[name][:3, :3])
    # the board hides the turning box: its spin carried on predicts the rotation to within a few degrees, a
    # fraction of how far it has turned from the last pose
    assert errs and unturned > 10.0 and max(errs) < 0.25 * unturned, (errs, unturned)


def test_reacquisition_of_a_half_hidden_object_excuses_the_hand_but_not_a_pose_behind_it():
    """Re-acquisition's partly-hidden bar: an object ~60% behind a hand, at its true pose, falls short of
    reacquire_conf on the plain score, and clears on the score with the hand in front excused (and its colours);
    the same object pushed back behind what the depth shows, or with less of it in the image than
    reacquire_in_image, does not."""
    from tracker.bench._scenes import make_scene
    from tracker.model.meshes import HELDOUT_SEED0, textured_shape
    from tracker.stage.render import Renderer
    from tracker.track.recovery import Job
    renderer = Renderer()
    mesh = textured_shape("box", HELDOUT_SEED0)
    sc = make_scene(mesh, np.random.default_rng(5), renderer, occlusion=(0.55, 0.65))
    tr = Tracker(ObjectModel("box", mesh), None, TrackerConfig(use_refiner=False, twin_every=0), renderer=renderer)
    obs = Observation.of(sc.rgb, sc.depth, sc.K)
    job = Job(1, obs, 0, 0, sc.T_gt, None, 1.0, 1)

    def clears(o, T):
        conf, occ = (float(x[0]) for x in tr.stage.dense_pair(o, T[None]))
        return conf, tr._clears(o, T, conf, job, occluded=occ)[0]
    conf, ok = clears(obs, sc.T_gt)
    assert conf < tr.cfg.reacquire_conf and ok
    behind = sc.T_gt.copy()
    behind[:3, 3] *= 1 + 0.5 * tr.model.diameter / np.linalg.norm(behind[:3, 3])
    assert not clears(obs, behind)[1]
    # the image cut so that only a sliver of the object is left in it: it scores high there, and is not re-acquired
    c = sc.T_gt[:3, 3]
    u = int(round(sc.K[0, 0] * (c[0] + 0.3 * tr.model.diameter) / c[2] + sc.K[0, 2]))
    K = sc.K.copy()
    K[0, 2] -= u
    edge = Observation.of(np.ascontiguousarray(sc.rgb[:, u:]), np.ascontiguousarray(sc.depth[:, u:]), K)
    conf, ok = clears(edge, sc.T_gt)
    assert conf > tr.cfg.reacquire_conf and not ok


def test_the_velocity_centre_after_a_loss_is_where_a_spinning_object_went():
    # the tracker's velocity moves a pose by a rotation about the camera's origin and a translation: for an object
    # 0.6 m away spinning about itself, the translation alone points ~1 m/s the wrong way
    from tracker.core.geometry import make_T, rotvec_to_mat
    from tracker.track.recovery import Job, hypothesis_centres
    from tracker.track.tracker import _velocity
    dt, lost_s = 1 / 30, 0.5
    T0 = make_T(np.eye(3), [0.05, 0.0, 0.6])
    T1 = make_T(rotvec_to_mat([0.0, 2.0 * dt, 0.0]), [0.05 + 0.1 * dt, 0.0, 0.6])   # 2 rad/s, 0.1 m/s along x
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    obs = Observation(np.zeros((480, 640, 3), np.uint8), np.zeros((480, 640), np.float32), K)
    job = Job(1, obs, 0, 1, T1, _velocity(T0, T1, dt), lost_s, 1)
    centres = hypothesis_centres(job, 0.1, 0.05, None, wide=False)
    assert len(centres) == 2
    went = T1[:3, 3] + np.array([0.1 * lost_s, 0.0, 0.0])
    # within a quarter of the 0.1 m diameter (the velocity is one frame's step per second: second order in the spin)
    assert np.linalg.norm(centres[1] - went) < 0.025


def test_an_object_found_near_its_last_place_but_turned_gets_the_dense_rotations_there():
    # a depth segment within 0.3 d of the last place is a centre of its own, not a duplicate of the last place:
    # only found centres get the dense rotation set, and an object turned while hidden needs it where it is
    # (the old dedup left the 180-degree twin at 0.37 as the best pose)
    from tracker.bench._scenes import make_scene
    from tracker.core.geometry import make_T, rotvec_to_mat
    from tracker.model.meshes import HELDOUT_SEED0, textured_shape
    from tracker.stage.render import Renderer
    from tracker.track.recovery import Job, hypothesis_centres
    renderer = Renderer()
    mesh = textured_shape("box", HELDOUT_SEED0)
    sc = make_scene(mesh, np.random.default_rng(3), renderer, occlusion=(0.0, 0.0))
    tr = Tracker(ObjectModel("box", mesh), _refiner(), TrackerConfig(use_refiner=True, twin_every=0),
                 renderer=renderer)
    d = tr.model.diameter
    c_true = sc.T_gt[:3, :3] @ tr.views.centre + sc.T_gt[:3, 3]
    last = make_T(rotvec_to_mat([np.radians(130), 0.0, 0.0]) @ sc.T_gt[:3, :3], sc.T_gt[:3, 3] + [0.16 * d, 0, 0])
    job = Job(1, Observation.of(sc.rgb, sc.depth, sc.K), 0, 0, last, None, 1.0, 1)
    found = hypothesis_centres(job, d, tr.model.hull_radius, tr._appearance)[1:]
    assert min((np.linalg.norm(c - c_true) for c in found), default=np.inf) < 0.12 * d
    tr._searches = 0   # the next search is a wide one
    res = tr._search(job, None)
    turn = np.degrees(np.arccos(np.clip((np.trace(res.T[:3, :3].T @ sc.T_gt[:3, :3]) - 1) / 2, -1, 1)))
    assert res.cleared and np.linalg.norm(res.T[:3, 3] - sc.T_gt[:3, 3]) < 0.05 * d and turn < 5

def test_a_search_that_ends_on_a_symmetric_twin_tries_the_twins_of_its_best_pose():
    # the screen ranks a box's turned poses by a faint print and the polish keeps the shape's fit, so a search can
    # end on a twin scoring low (here 0.27, 179 deg off); its best pose's twins, polished with the print, find it
    from tracker.bench._scenes import make_scene
    from tracker.core.geometry import mat_to_rotvec
    from tracker.model.meshes import HELDOUT_SEED0, textured_shape
    from tracker.stage.render import Renderer
    from tracker.track.recovery import Job
    renderer = Renderer()
    mesh = textured_shape("box", HELDOUT_SEED0)
    sc = make_scene(mesh, np.random.default_rng(3), renderer, occlusion=(0.0, 0.0))
    tr = Tracker(ObjectModel("box", mesh), _refiner(), TrackerConfig(use_refiner=True, twin_every=0),
                 renderer=renderer)
    ray = sc.T_gt[:3, 3] / np.linalg.norm(sc.T_gt[:3, 3])

    def along_ray(S):   # the twin's turn axis in the camera frame against the viewing ray
        a = mat_to_rotvec(S[:3, :3])
        return abs(float(sc.T_gt[:3, :3] @ (a / np.linalg.norm(a)) @ ray))
    # the twin turned about the axis most across the view: no turn about the ray reaches the object from it
    twin = sc.T_gt @ min(tr._twin_turns[0], key=along_ray)
    job = Job(1, Observation.of(sc.rgb, sc.depth, sc.K), 0, 0, twin, None, 0.2, 1)
    tr._searches = 1   # the next search, 0.2 s into the loss, is a narrow one: the last pose, moves and turns of it
    res = tr._search(job, None)
    assert tr.stats.global_searches == 0
    turn = np.degrees(np.arccos(np.clip((np.trace(res.T[:3, :3].T @ sc.T_gt[:3, :3]) - 1) / 2, -1, 1)))
    assert res.cleared and np.linalg.norm(res.T[:3, 3] - sc.T_gt[:3, 3]) < 0.05 * tr.model.diameter and turn < 5

@pytest.mark.parametrize("settle_refiner", [True, False])
def test_the_settling_pass_of_a_found_pose_runs_the_refiner_and_a_right_pose_still_passes(settle_refiner):
    """A pose found 10 deg and 0.1 d off a box in full view is verified, re-acquired within 0.01 d, with the settling
    pass through the refiner (its stages timed) or the polish alone (none)."""
    from types import SimpleNamespace
    from tracker.bench._scenes import make_scene
    from tracker.core.geometry import rotvec_to_mat
    from tracker.eval.metrics import add
    from tracker.model.meshes import HELDOUT_SEED0, textured_shape
    from tracker.stage.render import Renderer
    renderer = Renderer()
    mesh = textured_shape("box", HELDOUT_SEED0)
    sc = make_scene(mesh, np.random.default_rng(3), renderer, occlusion=(0.0, 0.0))
    model = ObjectModel("box", mesh)
    tr = Tracker(model, _refiner(), TrackerConfig(use_refiner=True, reacquire_settle_refiner=settle_refiner),
                 renderer=renderer)
    tr.init(sc.T_gt, 0)
    tr._lost_since = 0
    T0 = sc.T_gt.copy()
    T0[:3, :3] = rotvec_to_mat(np.radians(10.0) * np.array([0.6, 0.0, 0.8])) @ T0[:3, :3]
    T0[:3, 3] += 0.1 * model.diameter * np.array([0.6, -0.8, 0.0])
    stages = {}
    T, conf, ok, colours_ok, _ = tr._verified(Observation.of(sc.rgb, sc.depth, sc.K),
                                             SimpleNamespace(index=0, stamp_ns=0), T0, stages)
    assert ok and colours_ok and conf >= tr.cfg.reacquire_conf
    assert add(T, sc.T_gt, model.sample_points(500)) < 0.01 * model.diameter
    assert ("refiner_infer" in stages) == settle_refiner


def test_every_search_is_wide_once_the_object_has_been_lost_a_while():
    from tracker.core.geometry import make_T
    from tracker.model.meshes import HELDOUT_SEED0, textured_shape
    from tracker.track.recovery import Job
    tr = Tracker(ObjectModel("box", textured_shape("box", HELDOUT_SEED0)), None,
                 TrackerConfig(use_refiner=False, twin_every=0))
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    obs = Observation(np.zeros((480, 640, 3), np.uint8), np.full((480, 640), 0.8, np.float32), K)
    T = make_T(np.eye(3), [0.0, 0.0, 0.6])
    wide = []
    for k, lost_s in enumerate((0.1, 0.2, 0.3, tr.cfg.wide_after_s, tr.cfg.wide_after_s + 1.0)):
        before = tr.stats.global_searches
        tr._search(Job(1, obs, 0, k, T, None, lost_s, k), None)
        wide.append(tr.stats.global_searches > before)
    assert wide == [True, False, True, True, True]   # global_every 2 until wide_after_s, then every one


def _frame_five(rec):
    """(name, model, frame 5, its true pose, its Observation) of a recording."""
    name, model = _model(rec)
    with open_source(f"replay:{rec}:5:6") as src:
        f = next(iter(src))
    return name, model, f, f.gt[name], Observation.of(f.rgb, f.depth, f.intrinsics.K)


def test_a_reacquired_pose_upside_down_is_refused_for_its_symmetric_twins(box_sequence):
    # the rounded shape fits its flips alike; its print does not: a search can find a flip, which clears a dense
    # bar on depth, so re-acquisition checks the found pose against its twins before it tracks it (and refuses
    # it rather than take the twin, which has not been through the bar)
    from tracker.core.geometry import rotation_error_deg
    name, model, f, gt, obs = _frame_five(box_sequence)
    tr = Tracker(model, None, TrackerConfig(use_refiner=False, recovery="inline"))
    turns, exact = tr._twin_turns
    flips = [t for t, e in zip(turns, exact) if e and rotation_error_deg(t[:3, :3], np.eye(3)) > 170]
    assert flips
    kept = tr._reacquired_twin(obs, f.index, gt.copy(), {})
    assert kept is not None and rotation_error_deg(kept[:3, :3], gt[:3, :3]) < 5.0
    for turn in flips:
        assert tr._reacquired_twin(obs, f.index, gt @ turn, {}) is None


def test_a_twin_is_switched_to_only_when_it_is_well_supported_itself(box_sequence):
    # a flipped pose's true twin wins the check; a twin that scores below twin_min_conf (as under a hand, where
    # both score low and a few pixels of print decide nothing) is not switched to
    from tracker.core.geometry import rotation_error_deg
    from tracker.track.tracker import TwinJob
    name, model, f, gt, obs = _frame_five(box_sequence)
    verdicts = []
    for floor in (TrackerConfig().twin_min_conf, 1.01):
        tr = Tracker(model, None, TrackerConfig(use_refiner=False, recovery="inline", twin_min_conf=floor))
        turns, exact = tr._twin_turns
        flip = next(t for t, e in zip(turns, exact) if e and rotation_error_deg(t[:3, :3], np.eye(3)) > 170)
        v = tr._twin_verdict(TwinJob(0, obs, f.index, gt @ flip, tr.stage, turns, exact))
        verdicts.append(v)
    won, floored = verdicts
    assert won.best and rotation_error_deg(won.P[won.best][:3, :3], gt[:3, :3]) < 5.0
    assert won.scores[won.best] >= TrackerConfig().twin_min_conf
    assert floored.best == 0


def test_the_refiners_turn_about_an_axis_of_revolution_is_taken_out():
    # the shape of a can does not show a turn about its axis: the stage keeps the swing the refiner found and
    # drops its twist, with the axis line where the refiner put it; a box has no such axis
    import trimesh
    from tracker.core.geometry import make_T, rotation_error_deg, rotvec_to_mat
    from tracker.stage.twins import revolution_axis, twin_transforms, without_spin
    can = trimesh.creation.cylinder(radius=0.033, height=0.1, sections=64)
    a, c = revolution_axis(*twin_transforms(can))
    assert abs(abs(a[2]) - 1.0) < 1e-6
    assert revolution_axis(*twin_transforms(trimesh.creation.box([0.05, 0.08, 0.12]))) is None
    A = make_T(rotvec_to_mat([0.3, 0.2, 0.1]), [0.1, 0.0, 0.6])
    swing = make_T(rotvec_to_mat([np.radians(5), 0.0, 0.0]), [0.0, 0.0, 0.0])
    Rt = rotvec_to_mat(a * np.radians(40))
    B = A @ swing @ make_T(Rt, c - Rt @ c)
    B[:3, 3] += [0.004, -0.002, 0.003]
    out = without_spin(A, B, (a, c))
    assert rotation_error_deg(out[:3, :3], (A @ swing)[:3, :3]) < 1e-3
    assert np.allclose(out[:3, :3] @ c + out[:3, 3], B[:3, :3] @ c + B[:3, 3])
    assert np.allclose(without_spin(A, A, (a, c)), A)


def test_the_axis_of_revolution_is_found_when_the_tracker_is_made(box_sequence):
    # found lazily on the loop, it stalled the first refined frame by ~140 ms
    from tracker.stage.stage import _UNSET
    name, model = _model(box_sequence)
    tr = Tracker(model, None, TrackerConfig(use_refiner=False, recovery="inline"))
    assert tr.stage._axis is not _UNSET
    assert tr.stage.with_model(model, tr.views, tr.stage.axis)._axis is tr.stage.axis


@pytest.mark.parametrize("doubt", [8, 0])
def test_a_pose_tracked_at_low_confidence_is_replaced_by_a_search_that_finds_a_better_one(box_sequence, doubt):
    """A box tracked turned onto a symmetric twin (the shape fits, the print does not: a low score that neither
    loses it nor gets better) is righted by the doubt search, with the twin check off so that nothing else would;
    with doubt_frames 0 it stays wrong."""
    from dataclasses import replace
    from tracker.track.tracker import symmetries
    name, model = _model(box_sequence)
    (turns, exact), _ = symmetries(model)
    cfg = replace(TrackerConfig(use_refiner=USE_REFINER, recovery="wait", twin_every=0), doubt_frames=doubt)
    tr = Tracker(model, _refiner(), cfg)
    errs = []
    with open_source(f"replay:{box_sequence}") as src:
        for f in src:
            if tr.T is None:
                tr.init(f.gt[name] @ turns[int(np.argmax(exact))], f.stamp_ns)
                continue
            est = tr.step(f)
            errs.append(np.linalg.norm(est.T_cam_obj[:3, 3] - f.gt[name][:3, 3]) +
                        np.linalg.norm(est.T_cam_obj[:3, :3] - f.gt[name][:3, :3]))
    tr.close()
    # errs: translation (m) plus the rotation's Frobenius distance (2.83 at 180 deg, 0.25 at ~10 deg)
    if doubt:
        assert tr.stats.doubt_searches >= 1 and tr.stats.doubt_corrections >= 1
        assert errs[0] > 2.5 and errs[-1] < 0.25 and tr.state == TrackState.TRACKING
    else:
        assert tr.stats.doubt_searches == 0 and min(errs) > 2.5


def test_a_held_frame_carries_on_only_a_confident_frames_velocity(box_sequence):
    """Across frames held without depth, the velocity of a low-confidence frame (an occluder's drag) is not carried
    on: the last confident frame's is (a can dragged 0.05 d on the frame before a gripper covered it was walked
    0.23 d off in two held frames)."""
    name, model = _model(box_sequence)
    with open_source(f"replay:{box_sequence}") as src:
        frames = list(src)[:8]
    tr = Tracker(model, None, TrackerConfig(use_refiner=False))
    tr.init(frames[0].gt[name], frames[0].stamp_ns)
    for f in frames[1:6]:
        tr.step(f)
    assert tr._good_velocity is not None and tr._good_velocity[1] == tr.prev_stamp   # the last frame was confident
    good_step = np.linalg.norm(tr._good_velocity[0][3:]) * (frames[7].stamp_ns - frames[6].stamp_ns) * 1e-9
    # the next frame's pose accepted at a low score, dragged 2 cm sideways: its velocity is the drag's
    dragged = tr.T.copy()
    dragged[0, 3] += 0.02
    tr._accept(dragged, frames[6].stamp_ns)
    f = frames[7]
    near = f.gt[name][2, 3] - model.diameter / 2 - 0.05   # a gripper over all of it, 5 cm in front of its nearest point
    covered = np.where(f.depth > 0, np.minimum(f.depth, near), 0).astype(np.float32)
    est = tr.step(Frame(f.rgb, covered, f.intrinsics, f.stamp_ns, f.index))
    assert est.confidence == 0.0 and tr._held == 1 and est.state == TrackState.TRACKING
    moved = np.linalg.norm(est.T_cam_obj[:3, 3] - dragged[:3, 3])
    assert moved < good_step + 0.004 < 0.015   # the drag's velocity would have moved it another 1.8 cm


@pytest.mark.parametrize("scant", [True, False])
def test_a_prediction_with_scant_depth_is_tracked_where_the_stage_reaches_enough(box_sequence, scant):
    """An object a gripper mostly covers, its prediction lagging a few millimetres towards the gripper: the
    prediction has too little depth to judge it (held, it stays behind), but the stage from it reaches the
    object's visible third, which has: the frame is tracked, at the right place. With scant_depth_evidence 1 it
    is held."""
    from dataclasses import replace
    from tracker.track.recovery import depth_evidence
    name, model = _model(box_sequence)
    with open_source(f"replay:{box_sequence}") as src:
        frames = list(src)[:8]
    cfg = TrackerConfig(use_refiner=False)
    tr = Tracker(model, None, cfg if scant else replace(cfg, scant_depth_evidence=1.0))
    tr.init(frames[0].gt[name], frames[0].stamp_ns)
    for f in frames[1:6]:
        tr.step(f)
    f = frames[7]
    gt = f.gt[name]
    ys, xs = np.nonzero(f.mask)
    # a gripper 5 cm in front of the object over the left 65% of it
    rows = (np.arange(f.depth.shape[0])[:, None] >= ys.min() - 5) & (np.arange(f.depth.shape[0])[:, None] <= ys.max() + 5)
    cover = rows & (np.arange(f.depth.shape[1])[None, :] < xs.min() + 0.65 * (xs.max() - xs.min()))
    near = gt[2, 3] - model.diameter / 2 - 0.05
    depth = np.where(cover & (f.depth > 0), np.minimum(f.depth, near), f.depth).astype(np.float32)
    lagging = gt.copy()
    lagging[0, 3] -= 0.004
    tr.T, tr.T_prev, tr.velocity = lagging, None, None
    tau = tr.stage.sparse_cfg.tau(model.diameter)
    ev = [depth_evidence(tr.views, P, depth, f.intrinsics.K, tau) for P in (lagging, gt)]
    assert cfg.scant_depth_evidence <= ev[0] < cfg.min_depth_evidence <= ev[1]
    est = tr.step(Frame(f.rgb, depth, f.intrinsics, f.stamp_ns, f.index))
    err = np.linalg.norm(est.T_cam_obj[:3, 3] - gt[:3, 3])
    if scant:
        assert tr.stats.scant_tracked == 1 and tr._held == 0 and est.confidence >= cfg.soft_conf
        assert err < 0.0025 and est.state == TrackState.TRACKING
    else:
        assert tr.stats.scant_frames == 0 and tr._held == 1 and est.confidence == 0.0 and err > 0.0035


def test_the_loop_reacquires_near_the_carried_on_pose_while_the_worker_is_busy(occlusion_sequence, caplog):
    """With the recovery worker stuck in a search, an object that comes back where its motion carried it is
    tracked again by the loop's own look, within a few frames of showing, at the right pose."""
    import threading
    name, model = _model(occlusion_sequence)
    meta = json.loads((occlusion_sequence / "meta.json").read_text())
    _, occ_stop = meta["full_occlusion"][0]
    tr = Tracker(model, _refiner(), TrackerConfig(use_refiner=USE_REFINER))
    gate = threading.Event()
    tr._search = lambda job, stop, hint_mask=None, newer=None: gate.wait(60) and None
    states = {}
    with (caplog.at_level(logging.INFO, logger="tracker.track.tracker"),
          open_source(f"replay:{occlusion_sequence}") as src):
        for f in _after_gt_init(tr, src, name):
            states[f.index] = (tr.step(f), f.gt[name])
    gate.set()
    tr.close()
    assert tr.stats.losses >= 1 and tr.stats.looks >= 1
    back = [i for i in range(occ_stop, occ_stop + 8) if states[i][0].state == TrackState.TRACKING]
    assert back, "the loop must re-acquire on its own within 8 frames of reappearance"
    est, gt = states[back[0]]
    assert np.linalg.norm(est.T_cam_obj[:3, 3] - gt[:3, 3]) < 0.1 * model.diameter
    assert any("loop's look" in r.getMessage() for r in caplog.records)
    # and never while the object is hidden
    assert all(states[i][0].state == TrackState.LOST for i in range(occ_stop - 6, occ_stop - 3))


def test_fit_plane_finds_the_support_among_clutter():
    from tracker.core.geometry import fit_plane
    rng = np.random.default_rng(3)
    n_true = np.array([0.1, -0.9, 0.3]) / np.linalg.norm([0.1, -0.9, 0.3])
    e1 = np.cross(n_true, [1.0, 0, 0]); e1 /= np.linalg.norm(e1)
    e2 = np.cross(n_true, e1)
    uv = rng.uniform(-0.4, 0.4, (3000, 2))
    table = uv[:, :1] * e1 + uv[:, 1:] * e2 + n_true * (0.6 + rng.normal(0, 0.002, (3000, 1)))
    clutter = rng.uniform(-0.4, 0.4, (1500, 3)) + [0, 0, 0.6]
    n, d = fit_plane(np.r_[table, clutter], rng)
    if n @ n_true < 0:
        n, d = -n, -d
    assert np.degrees(np.arccos(min(1.0, n @ n_true))) < 2.0 and abs(d + 0.6) < 0.005
    assert fit_plane(rng.uniform(-1, 1, (2000, 3)), rng) is None   # no plane holds a fifth of a cloud
    assert fit_plane(table[:20], rng) is None


def test_recovery_lag_hands_each_result_over_lag_frames_later_and_repeats_exactly(occlusion_sequence):
    """recovery "lag" (the bench's stand-in for the paced worker): one search per recovery_lag_frames LOST frames,
    its result taken up that many frames after its own, and two runs give the same poses."""
    name, model = _model(occlusion_sequence)
    with open_source(f"replay:{occlusion_sequence}") as src:
        frames = list(src)

    def run():
        tr = Tracker(model, _refiner(), TrackerConfig(use_refiner=USE_REFINER, recovery="lag", recovery_lag_frames=4,
                                                      look_s=0.0))
        searched = []
        real = tr._search

        def search(job, stop, hint_mask=None, newer=None):
            if tr.state == TrackState.LOST:   # not a doubt search's
                searched.append(job.index)
            return real(job, stop, hint_mask, newer)
        tr._search = search
        tr.init(frames[0].gt[name], frames[0].stamp_ns)
        out = [tr.step(f) for f in frames[1:]]
        tr.close()
        return out, searched
    a, searched = run()
    b, _ = run()
    assert [e.state for e in a] == [e.state for e in b]
    assert all(np.array_equal(x.T_cam_obj, y.T_cam_obj) for x, y in zip(a, b))
    assert len(searched) >= 2 and all(j - i == 4 for i, j in zip(searched, searched[1:]))


def test_the_loop_looks_from_a_seed_once(box_sequence):
    """Long after a loss the loop's look tracks from a search's seed on the next frame only: tracked from again
    on every frame, a stale seed cost the loop a stage run per frame and starved the worker of the cores."""
    name, model = _model(box_sequence)
    with open_source(f"replay:{box_sequence}") as src:
        frames = list(src)[:3]
    tr = Tracker(model, None, TrackerConfig(use_refiner=False))
    tr.init(frames[0].gt[name], frames[0].stamp_ns)
    tr.state, tr._lost_since = TrackState.LOST, frames[0].stamp_ns - 10 * 10**9   # lost 10 s: past look_s
    tr._seed = frames[1].gt[name].copy()
    obs = [Observation.of(f.rgb, f.depth, f.intrinsics.K) for f in frames[1:]]
    T = tr._look(obs[0], frames[1], {})
    assert tr.stats.looks == 1 and T is not None
    assert np.linalg.norm(T[:3, 3] - frames[1].gt[name][:3, 3]) < 0.01
    assert tr._look(obs[1], frames[2], {}) is None and tr.stats.looks == 1   # the same seed: no second look
    tr._seed = frames[2].gt[name].copy()                                     # a new seed is looked from
    assert tr._look(obs[1], frames[2], {}) is not None and tr.stats.looks == 2
    tr.close()
