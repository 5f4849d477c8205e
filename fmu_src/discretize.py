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
    eye = np.eye(n)
    X2 = X @ X
    X3 = X2 @ X
    X4 = X2 @ X2
    c = _TAYLOR
    E = c[12] * X4 + c[11] * X3 + c[10] * X2 + c[9] * X + c[8] * eye
    E = E @ X4 + (c[7] * X3 + c[6] * X2 + c[5] * X + c[4] * eye)
    E = E @ X4 + (c[3] * X3 + c[2] * X2 + c[1] * X + c[0] * eye)
    s_max = int(s.max()) if s.size else 0
    for k in range(s_max):
        idx = np.nonzero(s > k)[0]
        if idx.size == len(E):
            E = E @ E
        else:
            E[idx] = E[idx] @ E[idx]
    return E


def zoh(A: np.ndarray, B: np.ndarray, dt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Zero-order-hold discretisation of ``x' = A x + B u`` over ``dt``, per node.

    Parameters
    ----------
    A : numpy.ndarray, shape (K, n, n)
    B : numpy.ndarray, shape (K, n, m) or (n, m)
    dt : numpy.ndarray, shape (K,)
        Step lengths, s.

    Returns
    -------
    Ad : numpy.ndarray, shape (K, n, n)
    Bd : numpy.ndarray, shape (K, n, m)
    """
    K, n, _ = A.shape
    B = np.broadcast_to(B, (K, n, B.shape[-1]))
    m = B.shape[-1]
    M = np.zeros((K, n + m, n + m))
    dt = np.asarray(dt, float)[:, None, None]
    M[:, :n, :n] = A * dt
    M[:, :n, n:] = B * dt
    E = expm_batch(M)
    return E[:, :n, :n], E[:, :n, n:]
