"""Zero-order-hold discretisation of a batch of linear(ised) models.

``x_{j+1} = Ad_j x_j + Bd_j u_j`` for ``x' = A_j x + B_j u`` with ``u`` held over
``dt_j``, computed from one matrix exponential of the augmented matrix
``[[A, B], [0, 0]] dt`` per node, all nodes at once (batched scaling and squaring). A constant
affine term is handled by the caller as an equivalent input offset.
"""

from __future__ import annotations

import math

import numpy as np

# Taylor coefficients 1/k!, k = 0..12.
_TAYLOR = tuple(1.0 / math.factorial(k) for k in range(13))
# Paterson-Stockmeyer blocks: row g holds the coefficients of I, X, X^2, X^3 in block g.
_PS_COEF = np.array([_TAYLOR[4 * g : 4 * g + 4] for g in range(3)])
#: 1-norm that the scaled matrix must not exceed.
_THETA = 0.5


def expm_batch(M: np.ndarray) -> np.ndarray:
    """Matrix exponential of a stack of square matrices.

    Scaling and squaring with a degree-12 Taylor polynomial, each matrix scaled by its
    own 1-norm.

    Parameters
    ----------
    M : numpy.ndarray, shape (K, n, n)

    Returns
    -------
    numpy.ndarray, shape (K, n, n)
    """
    M = np.asarray(M, float)
    n = M.shape[-1]
    # Each matrix gets its own scaling 2^-s_k; short steps then need fewer squarings.
    norms = np.abs(M).sum(axis=-2).max(axis=-1)
    s = np.where(norms <= _THETA, 0, np.ceil(np.log2(np.maximum(norms, _THETA) / _THETA))).astype(int)
    X = M * (0.5**s)[:, None, None]
    # Taylor polynomial of degree 12 by Paterson-Stockmeyer (5 batched products and no
    # linear solve, which numpy does slowly for small batched matrices). With
    # ||X||_1 <= 0.5 the truncation error is below 0.5^13 / 13! = 2e-14.
    eye = np.broadcast_to(np.eye(n), X.shape)
    X2 = X @ X
    X3 = X2 @ X
    X4 = X2 @ X2
    # The three degree-3 blocks of the Horner scheme in X4, in one contraction.
    P = np.einsum("gk,kbij->gbij", _PS_COEF, np.stack([eye, X, X2, X3]))
    E = (P[2] + _TAYLOR[12] * X4) @ X4 + P[1]
    E = E @ X4 + P[0]
    s_max = int(s.max()) if s.size else 0
    for k in range(s_max):
        idx = np.nonzero(s > k)[0]
        if idx.size == len(E):
            E = E @ E
        else:
            E[idx] = E[idx] @ E[idx]
    return E


def zoh(
    A: np.ndarray,
    B: np.ndarray,
    dt: np.ndarray,
    x_scale: np.ndarray | None = None,
    u_scale: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Zero-order-hold discretisation of ``x' = A x + B u`` over ``dt``, per node.

    Parameters
    ----------
    A : numpy.ndarray, shape (K, n, n)
    B : numpy.ndarray, shape (K, n, m) or (n, m)
    dt : numpy.ndarray, shape (K,)
        Step lengths, s.
    x_scale, u_scale : numpy.ndarray, shapes (n,) and (m,), optional
        Diagonal similarity ``x = D_x x~``, ``u = D_u u~`` applied before the exponential
        and undone after it. It changes nothing mathematically; balancing the blocks
        lowers the norm and so the number of squarings.

    Returns
    -------
    Ad : numpy.ndarray, shape (K, n, n)
    Bd : numpy.ndarray, shape (K, n, m)
    """
    K, n, _ = A.shape
    B = np.broadcast_to(B, (K, n, B.shape[-1]))
    m = B.shape[-1]
    dx = np.ones(n) if x_scale is None else np.asarray(x_scale, float)
    du = np.ones(m) if u_scale is None else np.asarray(u_scale, float)
    M = np.zeros((K, n + m, n + m))
    dt = np.asarray(dt, float)[:, None, None]
    M[:, :n, :n] = A * (dt * dx[None, None, :] / dx[None, :, None])
    M[:, :n, n:] = B * (dt * du[None, None, :] / dx[None, :, None])
    E = expm_batch(M)
    Ad = E[:, :n, :n] * (dx[None, :, None] / dx[None, None, :])
    Bd = E[:, :n, n:] * (dx[None, :, None] / du[None, None, :])
    return Ad, Bd
