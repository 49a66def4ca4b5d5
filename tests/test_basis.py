import copy

import pytest
import torch
from problems import random_rbf
from torch.func import hessian, jacrev

from lsdtorch.exceptions import ConfigError, ShapeError
from lsdtorch.models.basis import GaussianRBF, grid_centers, quadratic_bowl


@pytest.mark.parametrize("n", [1, 2, 3])
def test_rbf_gradients_and_hessians_equal_autograd(n, gen):
    rbf = random_rbf(n=n, k=5, seed=n)
    x = torch.randn(11, n, generator=gen, dtype=torch.float64)
    auto_grad = torch.stack([jacrev(rbf.values)(xi) for xi in x])  # (B, K, n)
    auto_hess = torch.stack([hessian(lambda z: rbf.values(z))(xi) for xi in x])  # (B, K, n, n)
    torch.testing.assert_close(rbf.gradients(x), auto_grad, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(rbf.hessians(x), auto_hess, rtol=1e-10, atol=1e-12)


def test_weighted_contractions_match_features(gen):
    rbf = random_rbf(n=3, k=9)
    x = torch.randn(4, 6, 3, generator=gen, dtype=torch.float64)  # (..., n) with two batch dims
    w = torch.randn(9, generator=gen, dtype=torch.float64)
    torch.testing.assert_close(rbf.weighted_value(x, w), rbf.values(x) @ w, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(
        rbf.weighted_grad(x, w),
        torch.einsum("...kn,k->...n", rbf.gradients(x), w),
        rtol=1e-10,
        atol=1e-12,
    )
    torch.testing.assert_close(
        rbf.weighted_hessian(x, w), torch.einsum("...kij,k->...ij", rbf.hessians(x), w)
    )


def test_gradcheck_rbf_values():
    rbf = random_rbf(n=2, k=4)
    x = torch.randn(3, 2, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(rbf.values, (x,))
    w = torch.randn(4, dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda z: rbf.weighted_grad(z, w), (x,))


def test_bowl():
    x = torch.tensor([[3.0, 4.0]], dtype=torch.float64)
    v, g, h = quadratic_bowl(x)
    torch.testing.assert_close(v, torch.tensor([25.0], dtype=torch.float64))
    torch.testing.assert_close(g, 2 * x)
    torch.testing.assert_close(h, 2 * torch.eye(2, dtype=torch.float64)[None])


def test_unbatched_in_unbatched_out():
    rbf = random_rbf(n=2, k=3)
    x = torch.zeros(2, dtype=torch.float64)
    assert rbf.values(x).shape == (3,)
    assert rbf.gradients(x).shape == (3, 2)
    assert rbf.hessians(x).shape == (3, 2, 2)


def test_grid_centers_cover_the_box():
    c = grid_centers(
        torch.tensor([0.0, -1.0], dtype=torch.float64),
        torch.tensor([1.0, 1.0], dtype=torch.float64),
        3,
    )
    assert c.shape == (9, 2)
    torch.testing.assert_close(c.min(0).values, torch.tensor([0.0, -1.0], dtype=torch.float64))
    torch.testing.assert_close(c.max(0).values, torch.tensor([1.0, 1.0], dtype=torch.float64))


def test_bad_input():
    with pytest.raises(ConfigError, match="widths: expected positive"):
        GaussianRBF(torch.zeros(2, 2, dtype=torch.float64), 0.0)
    with pytest.raises(ShapeError, match=r"widths: expected a scalar or shape \(2,\)"):
        GaussianRBF(torch.zeros(2, 2, dtype=torch.float64), torch.ones(3))
    with pytest.raises(ShapeError, match=r"centers: expected shape \(K, n\)"):
        GaussianRBF(torch.zeros(2, dtype=torch.float64), 1.0)
    rbf = random_rbf(n=2)
    with pytest.raises(ShapeError, match=r"x: expected shape \(\.\.\., 2\), got shape \(4, 3\)"):
        rbf.values(torch.zeros(4, 3, dtype=torch.float64))
    with pytest.raises(ConfigError, match="per_dim"):
        grid_centers(torch.zeros(2), torch.ones(2), 0)


def test_values_match_the_gaussian_formula_across_dtypes_and_loaded_state(gen):
    rbf = GaussianRBF(
        20 * torch.rand(7, 2, generator=gen, dtype=torch.float64) - 10,
        torch.rand(7, generator=gen, dtype=torch.float64) + 0.5,
    )
    x = 30 * torch.rand(50, 2, generator=gen, dtype=torch.float64) - 15
    want = torch.exp(-0.5 * ((x[:, None] - rbf.centers) ** 2).sum(-1) * rbf.inv_var)
    torch.testing.assert_close(rbf.values(x), want, rtol=1e-10, atol=1e-12)
    rbf32 = copy.deepcopy(rbf).to(torch.float32)  # .to() is in place on modules
    torch.testing.assert_close(rbf32.values(x.float()), want.float(), rtol=1e-4, atol=1e-6)
    # loading another basis's state re-derives the cached exponent factor
    other = GaussianRBF(torch.zeros(7, 2, dtype=torch.float64), 2.0)
    other.load_state_dict(rbf.state_dict())
    torch.testing.assert_close(other.values(x), want, rtol=1e-10, atol=1e-12)
