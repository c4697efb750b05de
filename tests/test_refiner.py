"""The ONNX refiner: the shipped model loads, matches its card and reduces pose error; bad models fail
clearly; the training loop runs and its export agrees with torch."""
import shutil

import numpy as np
import pytest

from tracker.stage.refiner import DEFAULT_MODEL, Refiner, RefinerError


def test_shipped_model_reduces_error():
    from tracker.bench._scenes import make_scene, perturb
    from tracker.core.geometry import rotation_error_deg
    from tracker.model.meshes import HELDOUT_SEED0, textured_shape
    from tracker.model.object_model import ObjectModel
    from tracker.stage.render import Renderer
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
    from tracker.learn.pairs import PairsConfig, build_shards
    from tracker.learn.train import NetConfig, RefinerNet, ShardData, TrainConfig, export_onnx, train
    cfg = PairsConfig(pool_size=4)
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


def test_training_resumes_from_its_checkpoint_exactly(tmp_path):
    torch = pytest.importorskip("torch")
    from tracker.learn.pairs import PairsConfig, build_shards
    from tracker.learn.train import NetConfig, RefinerNet, ShardData, TrainConfig, train
    paths = build_shards(tmp_path / "shards", 40, 20, seed=5, cfg=PairsConfig(pool_size=3), workers=1)
    data = ShardData(paths)
    cfg = TrainConfig(epochs=3, batch=8, max_minutes=600, threads=1)

    torch.manual_seed(0)
    full = RefinerNet(NetConfig(width=8))
    res_full = train(full, data, cfg, checkpoint=tmp_path / "a.pt")

    class Stop(Exception):
        pass

    def interrupt(net, curve):
        if len(curve) == 1:
            raise Stop  # the run dies after its first epoch's checkpoint
    torch.manual_seed(0)
    part = RefinerNet(NetConfig(width=8))
    with pytest.raises(Stop):
        train(part, data, cfg, checkpoint=tmp_path / "b.pt", on_epoch=interrupt)
    resumed = RefinerNet(NetConfig(width=8))  # fresh weights: everything must come from the checkpoint
    res = train(resumed, data, cfg, checkpoint=tmp_path / "b.pt", resume=True)
    assert [c["epoch"] for c in res["curve"]] == [1, 2, 3] and res["steps"] == res_full["steps"]
    for (k, a), b in zip(full.state_dict().items(), resumed.state_dict().values()):
        assert torch.equal(a, b), k
    assert res["curve"][-1]["train_loss"] == res_full["curve"][-1]["train_loss"]
    with pytest.raises(ValueError, match="other data or settings"):
        train(RefinerNet(NetConfig(width=8)), data, TrainConfig(epochs=4, batch=8), checkpoint=tmp_path / "b.pt",
              resume=True)
    with pytest.raises(FileNotFoundError):
        train(RefinerNet(NetConfig(width=8)), data, cfg, checkpoint=tmp_path / "none.pt", resume=True)


def test_onnx_weights_load_back_into_the_net(tmp_path):
    torch = pytest.importorskip("torch")
    import onnxruntime as ort
    from tracker.learn.train import NetConfig, RefinerNet, export_onnx, load_onnx_weights
    torch.manual_seed(1)
    net = RefinerNet(NetConfig(width=8))
    for mod in net.modules():  # non-trivial heads and batch-norm statistics
        if isinstance(mod, torch.nn.Linear):
            torch.nn.init.normal_(mod.weight, std=0.05)
        if isinstance(mod, torch.nn.BatchNorm2d):
            mod.running_mean.uniform_(-0.5, 0.5)
            mod.running_var.uniform_(0.5, 2.0)
    path = export_onnx(net, tmp_path / "m.onnx")
    back = load_onnx_weights(RefinerNet(NetConfig(width=8)), path).eval()
    x = torch.rand(3, 6, 64, 64), torch.rand(3, 6, 64, 64)
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    ref = sess.run(None, {"rendered": x[0].numpy(), "observed": x[1].numpy()})
    with torch.no_grad():
        got = back(*x)
    assert np.allclose(got[0].numpy(), ref[0], atol=1e-5) and np.allclose(got[1].numpy(), ref[1], atol=1e-5)
    with pytest.raises(ValueError, match="convolution .* has shape"):
        load_onnx_weights(RefinerNet(NetConfig(width=8, geo=False)), path)


def test_shard_stream_trains_on_new_pairs_each_epoch_and_resumes(tmp_path):
    torch = pytest.importorskip("torch")
    from tracker.learn.pairs import PairsConfig, build_shards
    from tracker.learn.train import NetConfig, RefinerNet, ShardStream, TrainConfig, train
    paths = build_shards(tmp_path / "shards", 50, 10, seed=6, cfg=PairsConfig(pool_size=3), workers=1)
    stream = ShardStream(paths, resident=2)
    assert len(stream) == 50 and len(stream.val) == 10 and stream.window_size == 20
    w0, w1 = stream.window(0), stream.window(1)
    assert not np.array_equal(w0.rot, w1.rot)  # another epoch, other pairs
    assert np.array_equal(stream.window(2).rot, w0.rot)  # 4 training shards, 2 at a time: wraps round
    cfg = TrainConfig(epochs=3, batch=8, max_minutes=600, threads=1, resident_shards=2)
    torch.manual_seed(0)
    full = RefinerNet(NetConfig(width=8))
    train(full, ShardStream(paths, 2), cfg, checkpoint=tmp_path / "a.pt")

    def interrupt(net, curve):
        if len(curve) == 2:
            raise KeyboardInterrupt
    torch.manual_seed(0)
    with pytest.raises(KeyboardInterrupt):
        train(RefinerNet(NetConfig(width=8)), ShardStream(paths, 2), cfg, checkpoint=tmp_path / "b.pt",
              on_epoch=interrupt)
    resumed = RefinerNet(NetConfig(width=8))
    res = train(resumed, ShardStream(paths, 2), cfg, checkpoint=tmp_path / "b.pt", resume=True)
    assert res["train_samples"] == 40 and len(res["curve"]) == 3
    for a, b in zip(full.state_dict().values(), resumed.state_dict().values()):
        assert torch.equal(a, b)
