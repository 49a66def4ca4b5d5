import pytest
import torch
from problems import random_rbf
from torch.func import hessian, jacrev

from lsdtorch.exceptions import ConfigError, ShapeError
from lsdtorch.models.controller import Controller
from lsdtorch.models.energy import Energy


def _energy(seed=0, n=2):
    rbf = random_rbf(n=n, k=6, seed=seed)
    w = torch.randn(7, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    w[0] = 0.7
    return Energy(rbf, w)


@pytest.mark.parametrize("n", [2, 3])
def test_energy_grad_hessian_equal_autograd(n, gen):
    V = _energy(n=n)
    x = torch.randn(9, n, generator=gen, dtype=torch.float64)
    torch.testing.assert_close(
        V.grad(x), torch.stack([jacrev(V)(xi) for xi in x]), rtol=1e-10, atol=1e-12
    )
    torch.testing.assert_close(
        V.hessian(x), torch.stack([hessian(V)(xi) for xi in x]), rtol=1e-10, atol=1e-12
    )


def test_energy_is_linear_in_its_features(gen):
    V = _energy()
    x = torch.randn(5, 2, generator=gen, dtype=torch.float64)
    w = V.weights
    torch.testing.assert_close(V.value_features(x) @ w, V(x))
    torch.testing.assert_close(V.grad_features(x) @ w, V.grad(x))
    torch.testing.assert_close(torch.einsum("bkij,k->bij", V.hessian_features(x), w), V.hessian(x))


def test_lipschitz_bound_holds(gen):
    V = _energy()
    x = 2 * torch.randn(2000, 2, generator=gen, dtype=torch.float64)
    spectral = torch.linalg.matrix_norm(V.hessian(x), ord=2)
    assert float(spectral.max()) <= V.lipschitz_grad()


@pytest.mark.parametrize("structure", ["diagonal", "full"])
def test_controller_features_and_autograd(structure, gen):
    V = _energy()
    rbf = random_rbf(n=2, k=5, seed=3)
    nv = 5 * (2 if structure == "diagonal" else 4) + 1
    f = Controller(rbf, V, structure, torch.randn(nv, generator=gen, dtype=torch.float64))
    x = torch.randn(8, 2, generator=gen, dtype=torch.float64)
    torch.testing.assert_close(f.features(x) @ f.weights, f(x), rtol=1e-10, atol=1e-12)
    # the RBF part equals sum_i W_i grad phi_i with grad phi_i from autograd
    W, wv = f._matrices(torch.float64)
    grads = torch.stack([jacrev(rbf.values)(xi) for xi in x])  # (B, K, n)
    if structure == "diagonal":
        ref = (grads * W).sum(1)
    else:
        ref = torch.einsum("kij,bkj->bi", W, grads)
    torch.testing.assert_close(f(x), ref + wv * V.grad(x), rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("n", [2, 3])
def test_derivatives_from_one_pass_and_with_given_weights(n, gen):
    V = _energy(n=n)
    x = torch.randn(4, 5, n, generator=gen, dtype=torch.float64)
    value, grad, H = V.derivatives(x, hessian=True)
    torch.testing.assert_close(value, V(x), rtol=1e-12, atol=1e-14)
    torch.testing.assert_close(grad, V.grad(x), rtol=1e-12, atol=1e-14)
    torch.testing.assert_close(
        H,
        torch.stack([hessian(V)(xi) for xi in x.reshape(-1, n)]).reshape(4, 5, n, n),
        rtol=1e-10,
        atol=1e-12,
    )
    assert V.derivatives(x)[2] is None
    # C weight vectors, one per leading batch: equal to C modules, and differentiable
    W = torch.randn(4, V.n_vars, generator=gen, dtype=torch.float64, requires_grad=True)
    vb, gb, Hb = V.derivatives(x, W, hessian=True)
    for c in range(4):
        ref = Energy(V.rbf, W[c].detach()).derivatives(x[c], hessian=True)
        for got, want in zip((vb[c], gb[c], Hb[c]), ref, strict=True):
            torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-14)
    (gw,) = torch.autograd.grad(vb.sum(), W)
    torch.testing.assert_close(gw, V.value_features(x).sum(1), rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("structure", ["diagonal", "full"])
def test_controller_with_given_weights_equals_features(structure, gen):
    V = _energy()
    rbf = random_rbf(n=2, k=5, seed=3)
    nv = 5 * (2 if structure == "diagonal" else 4) + 1
    f = Controller(rbf, V, structure)
    theta = torch.randn(3, nv, generator=gen, dtype=torch.float64)
    x = torch.randn(3, 2, 4, 2, generator=gen, dtype=torch.float64)
    got = f(x, weights=theta)
    for c in range(3):
        torch.testing.assert_close(got[c], f.features(x[c]) @ theta[c], rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(f(x[0], weights=theta[0]), got[0], rtol=1e-12, atol=0)


def test_default_controller_descends():
    V = _energy()
    f = Controller(random_rbf(n=2, k=3), V)
    x = torch.randn(100, 2, dtype=torch.float64)
    torch.testing.assert_close(f(x), -V.grad(x))


def test_state_dict_carries_everything(tmp_path):
    V = _energy()
    f = Controller(random_rbf(n=2, k=3), V, "full", torch.arange(13, dtype=torch.float64))
    torch.save(f, tmp_path / "f.pt")
    g = torch.load(tmp_path / "f.pt", weights_only=False)
    x = torch.randn(7, 2, dtype=torch.float64)
    torch.testing.assert_close(g(x), f(x), rtol=0, atol=0)
    assert {"weights", "rbf.centers", "rbf.inv_var", "energy.weights"} <= set(f.state_dict())


def test_bad_input():
    V = _energy()
    with pytest.raises(ShapeError, match=r"weights: expected shape \(7,\)"):
        Energy(V.rbf, torch.zeros(3))
    with pytest.raises(ConfigError, match="structure: expected one of 'diagonal', 'full'"):
        Controller(V.rbf, V, "banana")
    with pytest.raises(ShapeError, match="energy: expected dimension n=3"):
        Controller(random_rbf(n=3), V)
    with pytest.raises(ShapeError, match=r"x: expected shape \(\.\.\., 2\)"):
        V(torch.zeros(3, 5))
