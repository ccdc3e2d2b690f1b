"""mixture_nll against an independent float64 reference written with plain loops."""

from __future__ import annotations

import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from motioncnn_model.loss import mixture_nll  # noqa: E402


def reference_nll(
    logits: np.ndarray,
    pred: np.ndarray,
    gt: np.ndarray,
    valid: np.ndarray,
    normalize: str = "none",
    constant: bool = False,
) -> np.ndarray:
    """Per-sample NLL in float64 with Python loops (shares no code with the module)."""
    b, k, t, _ = pred.shape
    out = np.empty(b, dtype=np.float64)
    for i in range(b):
        c = [float(v) for v in logits[i]]
        top = max(c)
        log_z = top + math.log(sum(math.exp(v - top) for v in c))
        n_valid = int(sum(bool(v) for v in valid[i]))
        terms = []
        for m in range(k):
            sse = 0.0
            for s in range(t):
                if valid[i, s]:
                    dx = float(gt[i, s, 0]) - float(pred[i, m, s, 0])
                    dy = float(gt[i, s, 1]) - float(pred[i, m, s, 1])
                    sse += dx * dx + dy * dy
            ll = -0.5 * sse
            if constant:
                ll -= n_valid * math.log(2 * math.pi)
            if normalize == "valid_steps":
                ll /= max(n_valid, 1)
            terms.append(c[m] - log_z + ll)
        top = max(terms)
        out[i] = -(top + math.log(sum(math.exp(v - top) for v in terms)))
    return out


def make_case(seed: int, b: int = 6, k: int = 6, t: int = 80, scale: float = 3.0):
    rng = np.random.default_rng(seed)
    logits = rng.normal(0, 2, (b, k))
    gt = np.cumsum(rng.normal(1.0, 0.5, (b, t, 2)), axis=1)
    pred = gt[:, None] + rng.normal(0, scale, (b, k, t, 2))
    valid = rng.random((b, t)) < 0.8
    valid[0] = False  # no valid step at all
    if b > 1:
        valid[1] = False
        valid[1, min(37, t - 1)] = True  # a single valid step
    if b > 2:
        valid[2] = True  # fully valid
    gt[~valid] = -1.0  # what the store holds at invalid steps
    return logits, pred, gt, valid


def run(logits, pred, gt, valid, dtype=torch.float64, **kw):
    return mixture_nll(
        torch.tensor(logits, dtype=dtype),
        torch.tensor(pred, dtype=dtype),
        torch.tensor(gt, dtype=dtype),
        torch.tensor(valid),
        **kw,
    )


@pytest.mark.parametrize("normalize", ["none", "valid_steps"])
@pytest.mark.parametrize("constant", [False, True])
def test_matches_reference_float64(normalize: str, constant: bool) -> None:
    logits, pred, gt, valid = make_case(0)
    ref = reference_nll(logits, pred, gt, valid, normalize, constant)
    got = run(
        logits, pred, gt, valid, normalize=normalize, include_constant=constant, reduction="none"
    )
    np.testing.assert_allclose(got.numpy(), ref, rtol=1e-12, atol=1e-12)
    mean = run(logits, pred, gt, valid, normalize=normalize, include_constant=constant)
    np.testing.assert_allclose(float(mean), ref.mean(), rtol=1e-12)
    total = run(
        logits, pred, gt, valid, normalize=normalize, include_constant=constant, reduction="sum"
    )
    np.testing.assert_allclose(float(total), ref.sum(), rtol=1e-12)


def test_float32_matches_reference() -> None:
    logits, pred, gt, valid = make_case(1)
    ref = reference_nll(logits, pred, gt, valid)
    got = run(logits, pred, gt, valid, dtype=torch.float32, reduction="none")
    assert got.dtype == torch.float32
    np.testing.assert_allclose(got.numpy(), ref, rtol=2e-5, atol=1e-4)


def test_edge_cases() -> None:
    logits, pred, gt, valid = make_case(2)
    per = run(logits, pred, gt, valid, reduction="none").numpy()
    assert abs(per[0]) < 1e-12  # no valid step: contributes nothing
    # a single valid step: -logsumexp_k(log pi_k - 0.5 * err_k^2) at that step
    err = ((gt[1, 37] - pred[1, :, 37]) ** 2).sum(-1)
    log_pi = logits[1] - np.log(np.exp(logits[1]).sum())
    expect = -np.log(np.exp(log_pi - 0.5 * err).sum())
    np.testing.assert_allclose(per[1], expect, rtol=1e-10)
    # the normalised variant equals the plain one for a single valid step
    norm = run(logits, pred, gt, valid, normalize="valid_steps", reduction="none").numpy()
    np.testing.assert_allclose(norm[1], per[1], rtol=1e-12)
    assert abs(norm[0]) < 1e-12


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("normalize", ["none", "valid_steps"])
def test_large_errors_finite_with_finite_gradients(dtype: torch.dtype, normalize: str) -> None:
    logits, pred, gt, valid = make_case(3, scale=1.0)
    pred = pred + 5e4  # 50 km off: exp(-0.5 * sse) underflows without logsumexp
    ref = reference_nll(logits, pred, gt, valid, normalize)
    lg = torch.tensor(logits, dtype=dtype, requires_grad=True)
    pr = torch.tensor(pred, dtype=dtype, requires_grad=True)
    gt_t = torch.tensor(gt, dtype=dtype)
    gt_t[~torch.tensor(valid)] = float("nan")  # garbage at invalid steps must not leak
    loss = mixture_nll(lg, pr, gt_t, torch.tensor(valid), normalize=normalize, reduction="none")
    assert torch.isfinite(loss).all()
    rtol = 1e-12 if dtype == torch.float64 else 1e-5
    np.testing.assert_allclose(loss.detach().numpy(), ref, rtol=rtol, atol=1e-5)
    loss.mean().backward()
    assert torch.isfinite(lg.grad).all() and torch.isfinite(pr.grad).all()
    # samples without valid steps get no gradient
    assert float(pr.grad[0].abs().max()) == 0.0
    assert float(lg.grad[0].abs().max()) < 1e-6


def test_gradient_matches_reference_finite_differences() -> None:
    logits, pred, gt, valid = make_case(4, b=3, k=3, t=5, scale=0.5)
    lg = torch.tensor(logits, requires_grad=True)
    pr = torch.tensor(pred, requires_grad=True)
    mixture_nll(lg, pr, torch.tensor(gt), torch.tensor(valid)).backward()
    eps = 1e-6
    for idx in [(2, 1), (2, 0)]:
        up, down = logits.copy(), logits.copy()
        up[idx] += eps
        down[idx] -= eps
        num = (
            reference_nll(up, pred, gt, valid).mean() - reference_nll(down, pred, gt, valid).mean()
        ) / (2 * eps)
        np.testing.assert_allclose(lg.grad[idx].item(), num, rtol=1e-5, atol=1e-8)
    step = int(np.nonzero(valid[2])[0][0])
    idx4 = (2, 1, step, 0)
    up, down = pred.copy(), pred.copy()
    up[idx4] += eps
    down[idx4] -= eps
    num = (
        reference_nll(logits, up, gt, valid).mean() - reference_nll(logits, down, gt, valid).mean()
    ) / (2 * eps)
    np.testing.assert_allclose(pr.grad[idx4].item(), num, rtol=1e-5, atol=1e-8)


def test_bad_arguments() -> None:
    logits, pred, gt, valid = make_case(5, b=3)
    with pytest.raises(ValueError, match="normalize"):
        run(logits, pred, gt, valid, normalize="steps")
    with pytest.raises(ValueError, match="reduction"):
        run(logits, pred, gt, valid, reduction="max")
    with pytest.raises(ValueError, match="target"):
        run(logits, pred, gt[:, :10], valid)
