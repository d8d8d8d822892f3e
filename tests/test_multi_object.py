"""One network for many objects: per-object heads, histograms and loss terms, mixed-object data,
routing in predict, and the one-object multi-object network against the single-object path."""

import json
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from zebrajax import config, predict
from zebrajax.data import pipeline
from zebrajax.evaluation import validation
from zebrajax.model import checkpoint, losses
from zebrajax.model import network as model
from zebrajax.surface import demo
from zebrajax.surface import encoding as encoding_lib
from zebrajax.training import state as train_state
from zebrajax.training import step as step_lib
from tests import helpers
from tests.test_losses import _random_batch, brute_force
from tests.test_predict import K, _bbox, _pose, _render, oracle

BITS = 4


def _cfg(**kw):
    return losses.LossConfig.from_defaults(bits=BITS, radix=2, **kw)


# ------------------------------------------------------------------------------------------
# Loss: each object's histogram, weights and hierarchical term, against brute force.
# ------------------------------------------------------------------------------------------


def _expected(ml, cl, vis, cm, index, hist, K_, masked_mean):
    """Brute force: the one-object formulas on each object's samples, combined by sample count;
    the mask loss over the whole batch."""
    B = ml.shape[0]
    mask_loss = brute_force(ml, cl, vis, cm, np.zeros(BITS), 0, BITS)[2]
    code, new = 0.0, hist.copy()
    for k in range(K_):
        rows = np.flatnonzero(index == k)
        if not len(rows):
            continue
        first = np.isnan(hist[k]).all()
        _, h_k, _, code_k = brute_force(ml[rows], cl[rows], vis[rows], cm[rows],
                                        np.nan_to_num(hist[k]), 0 if first else 1, BITS,
                                        masked_mean=masked_mean)
        new[k] = h_k
        code += len(rows) / B * code_k
    return 3.0 * code + mask_loss, new, mask_loss, code


@pytest.mark.parametrize("masked_mean", [False, True])
def test_per_object_loss_and_histograms_match_brute_force(masked_mean):
    rng = np.random.default_rng(3)
    cfg = _cfg(masked_mean=masked_mean)
    K_ = 3
    hist_j = losses.init_hist(cfg, K_)
    hist_np = np.full((K_, BITS), np.nan)
    assert np.isnan(np.asarray(hist_j)).all() and hist_j.shape == (K_, BITS)
    fn = jax.jit(lambda o, b, h, i: losses.zebrapose_loss(o, b, h, jnp.int32(0), cfg, i))
    # Object 1 is absent at first, then the only one, then mixed.
    for index in ([0, 2, 0, 2, 2], [0, 0, 2, 0, 2], [1, 1, 1, 1, 1], [2, 1, 0, 1, 2]):
        index = np.asarray(index)
        ml, cl, vis, cm = _random_batch(rng, B=5, H=4, W=5, bits=BITS)
        loss, aux = fn({"mask": jnp.asarray(ml, jnp.float32), "codes": jnp.asarray(cl, jnp.float32)},
                       {"mask": jnp.asarray(vis), "codes": jnp.asarray(cm, jnp.int32)}, hist_j,
                       jnp.asarray(index, jnp.int32))
        ref_loss, hist_np, ref_mask, ref_code = _expected(ml, cl, vis, cm, index, hist_np, K_,
                                                          masked_mean)
        np.testing.assert_allclose(float(loss), ref_loss, rtol=1e-5)
        np.testing.assert_allclose(float(aux["metrics"]["code_loss"]), ref_code, rtol=1e-5)
        np.testing.assert_allclose(np.asarray(aux["hist"]), hist_np, rtol=1e-5, atol=1e-7)
        hist_j = aux["hist"]
        absent = sorted(set(range(K_)) - set(index.tolist()))
        assert np.isnan(np.asarray(aux["metrics"]["bit_error"])[absent]).all()


def test_each_objects_mask_fraction_against_brute_force():
    """object_mask_fraction: the predicted-mask pixels of each object's samples over their pixel
    count (NaN for an object not in the batch); the pooled fraction stays the batch's."""
    rng = np.random.default_rng(5)
    ml, cl, vis, cm = _random_batch(rng, B=6, H=4, W=5, bits=BITS)
    ml[np.asarray([1, 4])] = -5.0  # object 2's samples: an empty predicted mask
    index = np.asarray([0, 2, 0, 3, 2, 0])
    _, aux = losses.zebrapose_loss(
        {"mask": jnp.asarray(ml, jnp.float32), "codes": jnp.asarray(cl, jnp.float32)},
        {"mask": jnp.asarray(vis), "codes": jnp.asarray(cm, jnp.int32)},
        losses.init_hist(_cfg(), 4), jnp.int32(0), _cfg(), jnp.asarray(index, jnp.int32))
    frac = np.asarray(aux["metrics"]["object_mask_fraction"])
    prob = 1.0 / (1.0 + np.exp(-ml))
    for k in range(4):
        rows = index == k
        if rows.any():
            np.testing.assert_allclose(frac[k], np.mean(prob[rows] > 0.5), rtol=1e-6)
        else:
            assert np.isnan(frac[k])
    assert frac[2] == 0.0 and float(aux["metrics"]["pred_mask_fraction"]) > 0.0
    from zebrajax.training import loop
    # The collapse guard names the object whose own mask is empty, not the pooled batch's.
    assert loop.empty_masks(jax.device_get(aux["metrics"]), (1, 5, 8, 9)) == "obj 8"
    assert loop.empty_masks({"object_mask_fraction": np.asarray([0.1, np.nan])}, (1, 5)) == ""
    assert loop.empty_masks({"pred_mask_fraction": np.float32(0.0)}) == "the batch"
    # One-object networks keep the pooled fraction only.
    _, one = losses.zebrapose_loss(
        {"mask": jnp.asarray(ml, jnp.float32), "codes": jnp.asarray(cl, jnp.float32)},
        {"mask": jnp.asarray(vis), "codes": jnp.asarray(cm, jnp.int32)},
        losses.init_hist(_cfg()), jnp.int32(0), _cfg())
    assert "object_mask_fraction" not in one["metrics"]


def test_an_object_id_without_a_head_is_an_error_in_training():
    """network.object_index maps an unknown id to head 0; the training loop refuses such a batch
    before the step, naming the id and the heads."""
    from zebrajax.training import loop
    loop.check_object_ids(np.asarray([1, 5, 5]), (1, 5), "all_objects")
    with pytest.raises(ValueError, match=r"obj ids \[7\].*objects: \[1, 5\]"):
        loop.check_object_ids(np.asarray([1, 7, 5]), (1, 5), "all_objects")


def test_a_batch_of_one_object_leaves_the_others_histograms_unchanged():
    rng = np.random.default_rng(0)
    cfg = _cfg()
    before = jnp.asarray(rng.uniform(0.05, 0.5, (3, BITS)), jnp.float32)
    ml, cl, vis, cm = _random_batch(rng, B=4, H=4, W=4, bits=BITS)
    out = {"mask": jnp.asarray(ml, jnp.float32), "codes": jnp.asarray(cl, jnp.float32)}
    batch = {"mask": jnp.asarray(vis), "codes": jnp.asarray(cm, jnp.int32)}
    _, aux = losses.zebrapose_loss(out, batch, before, jnp.int32(7), cfg, jnp.full((4,), 2))
    after = np.asarray(aux["hist"])
    np.testing.assert_array_equal(after[:2], np.asarray(before)[:2])  # A batch of object 2 only
    assert not np.allclose(after[2], np.asarray(before)[2])
    # ... and its loss is object 2's one-object loss with object 2's histogram.
    single, aux1 = losses.zebrapose_loss(out, batch, before[2], jnp.int32(7), cfg)
    _, aux3 = losses.zebrapose_loss(out, batch, before, jnp.int32(7), cfg, jnp.full((4,), 2))
    np.testing.assert_allclose(float(single), float(_), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(aux1["hist"]), after[2], rtol=1e-6)


@pytest.mark.slow
def test_gradients_reach_only_the_heads_in_the_batch():
    net = model.ZebraPoseNet(model.NetConfig.from_defaults(bits=BITS, base_width=8,
                                                           blocks=(1, 1, 1, 1), heads=3))
    v = model.init_variables(net, jax.random.key(0), 32)
    batch = helpers.random_batch(4, 32, BITS)
    index = jnp.asarray([0, 2, 2, 0], jnp.int32)
    cfg = _cfg()

    def loss(params):
        out = net.apply({"params": params, "batch_stats": v["batch_stats"]},
                        jnp.asarray(batch["image"], jnp.float32) / 255.0, train=False,
                        obj_index=index)
        return losses.zebrapose_loss(out, {k: jnp.asarray(x) for k, x in batch.items()},
                                     losses.init_hist(cfg, 3), jnp.int32(0), cfg, index)[0]

    g = jax.grad(loss)(v["params"])["object_heads"]
    assert np.abs(np.asarray(g["kernel"][1])).max() == 0 and np.abs(np.asarray(g["bias"][1])).max() == 0
    assert np.abs(np.asarray(g["kernel"][0])).max() > 0 and np.abs(np.asarray(g["kernel"][2])).max() > 0


# ------------------------------------------------------------------------------------------
# Network: per-sample heads.
# ------------------------------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("radix", [2, 4])
def test_each_sample_uses_its_own_head(radix):
    net = model.ZebraPoseNet(model.NetConfig.from_defaults(bits=BITS, radix=radix, base_width=8,
                                                           blocks=(1, 1, 1, 1), heads=3))
    v = model.init_variables(net, jax.random.key(1), 32)
    x = jax.random.normal(jax.random.key(2), (3, 32, 32, 3))
    index = jnp.asarray([2, 0, 1], jnp.int32)
    out = net.apply(v, x, obj_index=index)
    n = BITS // (radix.bit_length() - 1)
    assert out["mask"].shape == (3, 16, 16)
    assert out["codes"].shape == ((3, 16, 16, n) if radix == 2 else (3, 16, 16, n, radix))
    # Head k by hand: the features into the head (the network without its head) times W_k.
    feats = net.apply(v, x, capture_intermediates=lambda m, _: m.name == "upsample_2",
                      obj_index=index)[1]["intermediates"]
    for b in range(3):
        alone = net.apply(v, x[b:b + 1], obj_index=jnp.asarray([int(index[b])]))
        np.testing.assert_allclose(np.asarray(alone["codes"][0]), np.asarray(out["codes"][b]),
                                   rtol=1e-4, atol=1e-5)
    assert "upsample_2" in feats
    kernel = np.asarray(v["params"]["object_heads"]["kernel"])
    bound = 1.0 / np.sqrt(kernel.shape[1])  # PyTorch's 1x1 conv init, per head
    assert kernel.shape[0] == 3 and np.abs(kernel).max() <= bound
    assert not np.allclose(kernel[0], kernel[1])
    with pytest.raises(ValueError, match="obj_index"):
        net.apply(v, x)


def test_heads_follow_objects_per_network():
    c = config.base()
    c.objects = (1, 5, 9)
    assert model.NetConfig.from_config(c).heads == 0
    c.objects_per_network = "all"
    assert model.NetConfig.from_config(c).heads == 3
    np.testing.assert_array_equal(model.object_index(jnp.asarray([9, 1, 5, 9]), c.objects),
                                  [2, 0, 1, 2])
    c.objects_per_network = "some"
    with pytest.raises(ValueError, match="objects_per_network"):
        config.validate(c)


# ------------------------------------------------------------------------------------------
# A one-object multi-object network is the single-object path.
# ------------------------------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("radix", [2, 4])
def test_one_object_multi_network_equals_the_single_object_path(radix):
    base = config.base()
    base.net.bits, base.net.radix, base.net.base_width = 8, radix, 8
    base.net.blocks = (1, 1, 1, 1)
    base.input_size, base.objects = 32, (5,)
    base.loss.hist_weighting = radix == 2
    multi = config.restore(json.loads(base.to_json()))
    multi.objects_per_network = "all"
    # Plain SGD: the weights then move by the gradients themselves (Adam's division by their RMS
    # would turn the float noise of a near-zero gradient into a full learning-rate step).
    tx = optax.sgd(0.05)
    s1 = train_state.create(base, jax.random.key(0), tx)
    s2 = train_state.create(multi, jax.random.key(0), tx)
    # The same weights: conv_1x1_4 (1, 1, C, O) is head 0 (C, O) (radix 4: mask and code convs
    # fused, mask first).
    p = dict(s2.params)
    if radix == 2:
        kern, bias = s1.params["conv_1x1_4"]["kernel"][0, 0], s1.params["conv_1x1_4"]["bias"]
    else:
        kern = jnp.concatenate([s1.params["conv_1x1_4_mask"]["kernel"][0, 0],
                                s1.params["conv_1x1_4_code"]["kernel"][0, 0]], axis=-1)
        bias = jnp.concatenate([s1.params["conv_1x1_4_mask"]["bias"],
                                s1.params["conv_1x1_4_code"]["bias"]])
    p["object_heads"] = {"kernel": kern[None], "bias": bias[None]}
    for k in s1.params:
        if not k.startswith("conv_1x1_4"):
            p[k] = s1.params[k]
    s2 = s2.replace(params=p, opt_state=tx.init(p))
    assert s2.hist.shape == (1, 8 if radix == 2 else 4) and np.isnan(np.asarray(s2.hist)).all()
    kw = dict(loss_cfg=losses.LossConfig.from_config(base), tx=tx, bgr=False)
    f1 = jax.jit(partial(step_lib.train_step, net=model.make_net(base), **kw))
    f2 = jax.jit(partial(step_lib.train_step, net=model.make_net(multi), objects=(5,), **kw))
    start = s1.params
    for i in range(3):
        batch = helpers.random_batch(4, 32, 8, seed=i)
        batch["obj_id"] = np.full((4,), 5, np.int32)
        s1, m1, _ = f1(s1, batch)
        s2, m2, _ = f2(s2, batch)
        np.testing.assert_allclose(float(m2["loss"]), float(m1["loss"]), rtol=1e-5)
        np.testing.assert_allclose(np.asarray(s2.hist)[0], np.asarray(s1.hist), rtol=1e-5, atol=1e-7)

    def close(new1, new2, old):  # the two paths' updates agree (a pixel whose mask probability
        d1 = np.asarray(new1) - np.asarray(old)  # sits at 0.5 may flip on float noise)
        d2 = np.asarray(new2) - np.asarray(old)
        assert np.linalg.norm(d2 - d1) <= 1e-2 * np.linalg.norm(d1) + 1e-5
        return np.linalg.norm(d1)

    for k in s1.params:
        if not k.startswith("conv_1x1_4"):
            for a, b, o in zip(jax.tree.leaves(s1.params[k]), jax.tree.leaves(s2.params[k]),
                               jax.tree.leaves(start[k])):
                close(a, b, o)
    if radix == 2:
        moved = close(s1.params["conv_1x1_4"]["kernel"][0, 0],
                      s2.params["object_heads"]["kernel"][0], kern)
    else:
        moved = close(s1.params["conv_1x1_4_code"]["kernel"][0, 0],
                      s2.params["object_heads"]["kernel"][0][:, 1:], kern[:, 1:])
    assert moved > 1e-3  # the steps did train the head


# ------------------------------------------------------------------------------------------
# Data: mixed-object sources.
# ------------------------------------------------------------------------------------------


class _Src:
    def __init__(self, obj, n):
        self.obj, self.n = obj, n

    def __len__(self):
        return self.n

    def __getitem__(self, i):
        assert 0 <= i < self.n
        return {"obj_id": self.obj, "i": i}


@settings(max_examples=40, deadline=None)
@given(st.lists(st.integers(1, 9), min_size=1, max_size=5))
def test_objects_source_balanced_and_proportional(sizes):
    srcs = [_Src(k, n) for k, n in enumerate(sizes)]
    prop = pipeline.ObjectsSource(srcs, "proportional")
    assert len(prop) == sum(sizes)
    seen = sorted((prop[i]["obj_id"], prop[i]["i"]) for i in range(len(prop)))
    assert seen == sorted((k, i) for k, n in enumerate(sizes) for i in range(n))  # each once
    bal = pipeline.ObjectsSource(srcs, "balanced")
    assert len(bal) == len(sizes) * max(sizes)
    items = [bal[i] for i in range(len(bal))]
    counts = np.bincount([e["obj_id"] for e in items], minlength=len(sizes))
    assert (counts == max(sizes)).all()  # every object equally often
    for k, n in enumerate(sizes):  # and every instance of each object read
        assert {e["i"] for e in items if e["obj_id"] == k} == set(range(n))
    with pytest.raises(ValueError, match="sampling"):
        pipeline.ObjectsSource(srcs, "uniform")


# ------------------------------------------------------------------------------------------
# Inference: routing by obj id, and the validation summary over objects.
# ------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_router_sends_each_box_to_its_objects_predictor():
    """Two objects, each with its oracle network (its own rendered code map) and encoding: each
    box must be posed by its object's, whatever the order; a wrong id is refused."""
    preds, maps = {}, {}
    for obj, t in {1: [-90.0, 0.0, 700.0], 2: [100.0, 10.0, 750.0]}.items():
        enc = encoding_lib.encode_mesh(demo.demo_mesh(obj), bits=16, seed=0)
        R, t = _pose(obj, t)
        code_map = _render(enc, R, t)
        preds[obj] = predict.Predictor(oracle(code_map, 16), enc, obj_id=obj)
        maps[obj] = (code_map, R, t)
    router = predict.ObjectRouter(preds)
    assert router.objects == (1, 2) and router.select(2) is preds[2]
    img = np.zeros((480, 640, 3), np.uint8)
    box1, box2 = _bbox(maps[1][0]), _bbox(maps[2][0])
    poses = router.predict(img, K, [box2, box1], obj_ids=[2, 1])
    for p, obj in zip(poses, (2, 1)):
        assert p.ok, p.reason
        assert np.linalg.norm(p.t - maps[obj][2]) < 5.0
    # The same box routed to the other object is posed with the other's codes: not its pose.
    (wrong,) = router.predict(img, K, [box1], obj_ids=[2])
    assert not wrong.ok or np.linalg.norm(wrong.t - maps[1][2]) > 5.0
    with pytest.raises(ValueError, match="obj_ids"):
        router.predict(img, K, [box1])  # two objects: ids needed
    with pytest.raises(ValueError, match=r"\[7\]"):
        router.predict(img, K, [box1], obj_ids=[7])
    with pytest.raises(ValueError, match="2 boxes"):
        router.predict(img, K, [box1, box2], obj_ids=[1])
    with pytest.raises(ValueError, match="obj 1"):
        preds[1].predict(img, K, [box1], obj_ids=[2])


@pytest.mark.slow
def test_multi_object_predictors_use_their_heads():
    c = config.base()
    c.net.bits, c.net.base_width, c.net.blocks = 8, 8, (1, 1, 1, 1)
    c.input_size, c.objects, c.objects_per_network = 32, (3, 4), "all"
    net = model.make_net(c)
    v = model.init_variables(net, jax.random.key(0), 32)
    rois = np.random.default_rng(0).integers(0, 255, (2, 32, 32, 3), np.uint8)
    for head, obj in enumerate(c.objects):
        pred = predict.from_variables(c, v, None, obj)
        assert pred.head == head
        mask, codes = pred.raw_outputs(rois)
        want = net.apply(v, model.normalize_images(jnp.asarray(rois)),
                         obj_index=jnp.full((2,), head))
        np.testing.assert_allclose(codes, np.asarray(want["codes"]), rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="no head"):
        predict.from_variables(c, v, None, 9)


def test_validation_summary_over_objects():
    a = {"add_s_recall": 0.5, "auc_add_s_or_add": 40.0, "auc_add_s": 50.0, "instances": 10, "failed": 1}
    b = {"add_s_recall": 0.1, "auc_add_s_or_add": 20.0, "auc_add_s": 30.0, "instances": 30, "failed": 5}
    s = validation.combine({1: a, 2: b})
    assert s["add_s_recall"] == pytest.approx(0.3) and s["auc_add_s"] == pytest.approx(40.0)
    assert s["instances"] == 40 and s["failed"] == 6 and s["per_object"]["2"] == b
    assert validation.combine({1: a}) == a


def test_layout_finds_each_objects_network(tmp_path):
    run = tmp_path / "run"
    (run / "obj_000002" / "checkpoints").mkdir(parents=True)
    assert checkpoint.is_run_dir(str(run))
    assert checkpoint.object_network(str(run), 2) == str(run / "obj_000002")
    with pytest.raises(FileNotFoundError, match="obj 3"):
        checkpoint.object_network(str(run), 3)
    assert not checkpoint.is_run_dir(str(run / "obj_000002"))
