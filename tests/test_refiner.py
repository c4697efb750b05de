"""The ONNX refiner: the shipped model loads, matches its card and reduces pose error; bad models fail
clearly; the training loop runs and its export agrees with torch."""
import shutil

import numpy as np
import pytest

from tracker.refiner import DEFAULT_MODEL, Refiner, RefinerError


def test_shipped_model_reduces_error():
    from tracker.bench._scenes import make_scene, perturb
    from tracker.geometry import rotation_error_deg
    from tracker.meshes import HELDOUT_SEED0, textured_shape
    from tracker.object_model import ObjectModel
    from tracker.render import Renderer
    rng = np.random.default_rng(5)
    renderer = Renderer()
    ref = Refiner(renderer=renderer)
    before, after = [], []
    for k, kind in enumerate(("box", "superquadric", "bottle", "blob")):
        mesh = textured_shape(kind, HELDOUT_SEED0 + 50 + k)
        model = ObjectModel(kind, mesh)
        for _ in range(3):
            sc = make_scene(mesh, rng, renderer, occlusion=(0.0, 0.2))
            T0 = perturb(rng, sc.T_gt, 15.0, 0.1 * model.diameter)
            T = ref.refine(model, sc.rgb, sc.depth, sc.K, T0, iterations=3)
            err = lambda A: rotation_error_deg(A[:3, :3], sc.T_gt[:3, :3]) + \
                np.linalg.norm(A[:3, 3] - sc.T_gt[:3, 3]) * 1000 / 2  # degrees + half millimetres
            before.append(err(T0))
            after.append(err(T))
    assert np.median(after) < 0.7 * np.median(before)


def test_contract_mismatch_is_clear(tmp_path):
    bad = tmp_path / "refiner.onnx"
    shutil.copy(DEFAULT_MODEL, bad)
    card = DEFAULT_MODEL.with_name("MODEL_CARD.md").read_text()
    (tmp_path / "MODEL_CARD.md").write_text(card.replace('"S": 64', '"S": 96'))
    with pytest.raises(RefinerError, match="card says N x 6 x 96 x 96"):
        Refiner(bad)
    (tmp_path / "MODEL_CARD.md").write_text(card.replace('"rendered"', '"render"'))
    with pytest.raises(RefinerError, match="do not match the card"):
        Refiner(bad)
    bad.write_bytes(b"\x00garbage")
    (tmp_path / "MODEL_CARD.md").write_text(card)
    with pytest.raises(RefinerError, match="cannot load the ONNX model"):
        Refiner(bad)
    with pytest.raises(RefinerError, match="not found"):
        Refiner(tmp_path / "missing.onnx")


def test_training_runs_and_export_agrees_with_torch(tmp_path):
    torch = pytest.importorskip("torch")
    import onnxruntime as ort
    from tracker.learn.synth import SynthConfig, build_shards
    from tracker.learn.train import NetConfig, RefinerNet, ShardData, TrainConfig, export_onnx, train
    cfg = SynthConfig(pool_size=4)
    paths = build_shards(tmp_path / "shards", 48, 24, seed=3, cfg=cfg, workers=1)
    data = ShardData(paths)
    assert len(data) == 48
    net = RefinerNet(NetConfig(width=8))
    res = train(net, data, TrainConfig(epochs=2, batch=16, max_minutes=2))
    assert res["steps"] >= 4 and np.isfinite(res["curve"][-1]["train_loss"])
    path = export_onnx(net, tmp_path / "tiny.onnx")
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    r, o, _, _ = data.batch(np.arange(5))
    with torch.no_grad():
        tr, tt = net.eval()(r, o)
    orr, ott = sess.run(None, {"rendered": r.numpy(), "observed": o.numpy()})
    assert np.allclose(orr, tr.numpy(), atol=1e-4) and np.allclose(ott, tt.numpy(), atol=1e-4)
