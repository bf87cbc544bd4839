import numpy as np
import torch

from mcnd.geometry import se3


def test_exp_log_round_trip():
    torch.manual_seed(0)
    xi = torch.randn(64, 6, dtype=torch.float64)
    xi[:, 3:] *= 0.9
    T = se3.exp(xi)
    assert torch.allclose(se3.log(T), xi, atol=1e-9)
    R = T[:, :3, :3]
    eye = torch.eye(3, dtype=torch.float64).expand_as(R)
    assert torch.allclose(R @ R.transpose(1, 2), eye, atol=1e-12)


def test_small_angles_and_gradients_finite():
    xi = torch.tensor([0.1, -0.2, 0.3, 1e-9, 0.0, -1e-9], dtype=torch.float64, requires_grad=True)
    T = se3.exp(xi)
    assert torch.allclose(se3.log(T.detach()), xi.detach(), atol=1e-12)
    T.sum().backward()
    assert torch.isfinite(xi.grad).all()


def test_log_near_pi():
    axis = np.array([1.0, 2.0, -0.5]) / np.linalg.norm([1.0, 2.0, -0.5])
    xi = torch.tensor([0.3, 0.1, 0.2, *(axis * (np.pi - 1e-5))], dtype=torch.float64)
    assert torch.allclose(se3.log(se3.exp(xi)), xi, atol=1e-5)


def test_inverse_adjoint_and_transform():
    torch.manual_seed(1)
    T = se3.exp(torch.randn(6, dtype=torch.float64))
    assert torch.allclose(se3.inv(T) @ T, torch.eye(4, dtype=torch.float64), atol=1e-12)
    xi = torch.randn(6, dtype=torch.float64) * 0.1
    lhs = T @ se3.exp(xi) @ se3.inv(T)
    rhs = se3.exp(se3.adjoint(T) @ xi)
    assert torch.allclose(lhs, rhs, atol=1e-10)
    p = torch.randn(10, 3, dtype=torch.float64)
    ph = torch.cat([p, torch.ones(10, 1, dtype=torch.float64)], 1)
    assert torch.allclose(se3.transform(T, p), (ph @ T.T)[:, :3], atol=1e-12)
