"""losses: the ZebraPose loss against a brute-force NumPy implementation, over several steps."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from zebrajax.model import losses


def _sigmoid(z):
    return 1.0 / (1.0 + math.exp(-z))


def _bce(z, g):  # BCEWithLogits for one value, written the textbook way
    return -(g * math.log(_sigmoid(z)) + (1 - g) * math.log(_sigmoid(-z)))


def brute_force(mask_logit, code_logit, vis, code_map, hist, step, bits, radix=2, weighting=True,
                s=3.0, c=0.51, lam=0.05, alpha=3.0, masked_mean=False, mask_loss="l1"):
    """Pixel loops over the formulas of zebrapose-reference §6 (radix 2: per bit; else CE);
    ``mask_loss="bce"``: the textbook cross-entropy of the mask probability instead of L1."""
    B, H, W = mask_logit.shape
    k = radix.bit_length() - 1
    n = bits // k
    mask_px = ((lambda z, m: abs(_sigmoid(z) - m)) if mask_loss == "l1" else _bce)
    mask_loss = sum(mask_px(mask_logit[b, y, x], vis[b, y, x])
                    for b in range(B) for y in range(H) for x in range(W)) / (B * H * W)
    M = np.array([[[1.0 if _sigmoid(mask_logit[b, y, x]) > 0.5 else 0.0 for x in range(W)]
                   for y in range(H)] for b in range(B)])
    digits = np.zeros((B, H, W, n), int)
    for b in range(B):
        for y in range(H):
            for x in range(W):
                cid = max(int(code_map[b, y, x]), 0)
                s_bin = format(cid, f"0{bits}b")
                digits[b, y, x] = [int(s_bin[i * k:(i + 1) * k], 2) for i in range(n)]
    err = np.zeros(n)
    per = np.zeros(n)
    for j in range(n):
        for b in range(B):
            for y in range(H):
                for x in range(W):
                    g = digits[b, y, x, j]
                    if radix == 2:
                        z = code_logit[b, y, x, j]
                        pred_bit = 1 if _sigmoid(z) > 0.5 else 0
                        err[j] += abs(pred_bit - g) * M[b, y, x]
                        ell = _bce(M[b, y, x] * z, g)
                    else:
                        zs = code_logit[b, y, x, j] * M[b, y, x]
                        err[j] += (int(np.argmax(code_logit[b, y, x, j])) != g) * M[b, y, x]
                        mx = max(zs)
                        ell = -(zs[g] - mx - math.log(sum(math.exp(v - mx) for v in zs)))
                    per[j] += ell * (M[b, y, x] if masked_mean else 1.0)
    h = err / (M.sum() + 1.0)
    new_hist = h if step == 0 else lam * h + (1 - lam) * hist
    w = np.exp(s * np.minimum(new_hist, c - new_hist)) if weighting else np.ones(n)
    per = per / (max(M.sum(), 1.0) if masked_mean else B * H * W)
    code_loss = float(np.sum(w * per) / np.sum(w))
    return alpha * code_loss + mask_loss, new_hist, mask_loss, code_loss


def _random_batch(rng, B=2, H=5, W=6, bits=4, radix=2):
    n = bits // (radix.bit_length() - 1)
    mask_logit = rng.normal(0.3, 1.5, (B, H, W))
    shape = (B, H, W, n) if radix == 2 else (B, H, W, n, radix)
    code_logit = rng.normal(0, 2.0, shape)
    vis = (rng.random((B, H, W)) < 0.5).astype(float)
    code_map = np.where(rng.random((B, H, W)) < 0.7, rng.integers(0, 2**bits, (B, H, W)), -1)
    return mask_logit, code_logit, vis, code_map


@pytest.mark.parametrize("weighting,masked_mean,s,c,mask_loss", [
    (True, False, 3.0, 0.51, "l1"), (False, False, 3.0, 0.51, "l1"), (True, True, 0.5, 0.5, "l1"),
    (True, True, 3.0, 0.51, "bce")])
def test_binary_loss_and_histogram_over_steps(weighting, masked_mean, s, c, mask_loss):
    rng = np.random.default_rng(0)
    bits = 4
    cfg = losses.LossConfig.from_defaults(bits=bits, radix=2, hist_weighting=weighting, sharpness=s, center=c,
                            masked_mean=masked_mean, mask_loss=mask_loss)
    fn = jax.jit(lambda o, b, h, st: losses.zebrapose_loss(o, b, h, st, cfg))
    hist_j = losses.init_hist(cfg)
    hist_np = np.zeros(bits)
    for step in range(4):
        ml, cl, vis, cm = _random_batch(rng, bits=bits)
        loss, aux = fn({"mask": jnp.asarray(ml, jnp.float32), "codes": jnp.asarray(cl, jnp.float32)},
                       {"mask": jnp.asarray(vis), "codes": jnp.asarray(cm, jnp.int32)},
                       hist_j, jnp.int32(step))
        ref_loss, hist_np, ref_mask, ref_code = brute_force(
            ml, cl, vis, cm, hist_np, step, bits, weighting=weighting, s=s, c=c,
            masked_mean=masked_mean, mask_loss=mask_loss)
        hist_j = aux["hist"]
        np.testing.assert_allclose(float(loss), ref_loss, rtol=2e-5)
        np.testing.assert_allclose(float(aux["metrics"]["mask_loss"]), ref_mask, rtol=2e-5)
        np.testing.assert_allclose(float(aux["metrics"]["code_loss"]), ref_code, rtol=2e-5)
        np.testing.assert_allclose(np.asarray(hist_j), hist_np, rtol=1e-5, atol=1e-7)


@pytest.mark.slow
@pytest.mark.parametrize("radix", [4, 16])
def test_radix_cross_entropy(radix):
    rng = np.random.default_rng(1)
    bits = 8
    cfg = losses.LossConfig.from_defaults(bits=bits, radix=radix, hist_weighting=False)
    hist = losses.init_hist(cfg)
    hist_np = np.zeros(cfg.num_digits)
    for step in range(2):
        ml, cl, vis, cm = _random_batch(rng, B=1, H=4, W=3, bits=bits, radix=radix)
        loss, aux = losses.zebrapose_loss(
            {"mask": jnp.asarray(ml, jnp.float32), "codes": jnp.asarray(cl, jnp.float32)},
            {"mask": jnp.asarray(vis), "codes": jnp.asarray(cm, jnp.int32)}, hist, jnp.int32(step), cfg)
        ref, hist_np, _, _ = brute_force(ml, cl, vis, cm, hist_np, step, bits, radix=radix,
                                         weighting=False)
        hist = aux["hist"]
        np.testing.assert_allclose(float(loss), ref, rtol=2e-5)
        np.testing.assert_allclose(np.asarray(hist), hist_np, rtol=1e-5, atol=1e-7)


def test_weights_closed_form():
    cfg = losses.LossConfig.from_defaults(bits=4)
    w = np.asarray(losses.hist_weights(jnp.array([0.0, 0.255, 0.51, 0.7]), cfg))
    np.testing.assert_allclose(w, [1.0, math.exp(0.765), 1.0, math.exp(3 * (0.51 - 0.7))], rtol=1e-6)


@pytest.mark.slow
def test_gradients_only_through_predicted_mask():
    cfg = losses.LossConfig.from_defaults(bits=2)
    mask = jnp.array([[[5.0, -5.0]]])  # pixel 0 predicted object, pixel 1 background
    codes = jnp.zeros((1, 1, 2, 2))
    batch = {"mask": jnp.array([[[1.0, 0.0]]]), "codes": jnp.array([[[3, 3]]])}
    g = jax.grad(lambda c: losses.zebrapose_loss({"mask": mask, "codes": c}, batch,
                                                 losses.init_hist(cfg), jnp.int32(0), cfg)[0])(codes)
    assert np.all(np.asarray(g[0, 0, 0]) != 0) and np.all(np.asarray(g[0, 0, 1]) == 0)


@pytest.mark.parametrize("mask_loss", ["l1", "bce"])
def test_mask_gradient_on_an_empty_predicted_mask(mask_loss):
    """The collapse fixed point: every logit at -8 (an empty mask), 1 object pixel in 8.  The L1
    gradient on the missed object pixel is sigmoid'(-8) / N (vanishing); BCE's is
    (sigmoid(-8) - 1) / N, in closed form."""
    cfg = losses.LossConfig.from_defaults(bits=2, mask_loss=mask_loss)
    z = jnp.full((1, 1, 8), -8.0)
    m = jnp.zeros((1, 1, 8)).at[0, 0, 0].set(1.0)
    batch = {"mask": m, "codes": jnp.full((1, 1, 8), -1)}
    g = jax.grad(lambda z: losses.zebrapose_loss({"mask": z, "codes": jnp.zeros((1, 1, 8, 2))},
                                                 batch, losses.init_hist(cfg), jnp.int32(0),
                                                 cfg)[0])(z)
    sig = _sigmoid(-8.0)
    obj, bg = float(g[0, 0, 0]), float(g[0, 0, 1])
    if mask_loss == "l1":
        np.testing.assert_allclose([obj, bg], [-sig * (1 - sig) / 8, sig * (1 - sig) / 8], rtol=1e-4)
        assert abs(obj) < 1e-4
    else:
        np.testing.assert_allclose([obj, bg], [(sig - 1) / 8, sig / 8], rtol=1e-4)
        assert abs(obj) > 0.1


def test_digit_targets_background_is_zero():
    cfg = losses.LossConfig.from_defaults(bits=4, radix=4, hist_weighting=False)
    d = losses.digit_targets(jnp.array([[[-1, 0b1101]]]), cfg)
    assert np.asarray(d).tolist() == [[[[0, 0], [3, 1]]]]


def test_config_errors():
    with pytest.raises(ValueError, match="mask_loss"):
        losses.LossConfig.from_defaults(bits=4, mask_loss="dice")
    with pytest.raises(ValueError, match="only for binary"):
        losses.LossConfig.from_defaults(bits=16, radix=4)
    with pytest.raises(ValueError, match="not a multiple"):
        losses.LossConfig.from_defaults(bits=10, radix=16, hist_weighting=False)
