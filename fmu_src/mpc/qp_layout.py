"""The sparsity layout of the LTV-MPC QP: where every decision variable, row and value goes.

Decision vector ``z = [x_1 .. x_N, u_0 .. u_{N-1}, s_1 .. s_N, a_1 .. a_N]`` (states,
scaled input deviations, state-bound slacks ``s_j`` with one entry per softened component,
keep-out slacks). Constraint rows, in order: the dynamics, the input bounds, the soft state
bounds (upper then lower row per softened component and node), the keep-out rows (``K`` per
node) and the slacks' non-negativity.

A softened component is a state of the node, ``x_j[i]``, or (a *rate* component) the
difference of a state between consecutive nodes over the step, ``(x_j[i] - x_{j-1}[i]) /
dt_{j-1}``: the mean rate of that state over the step (the vertical speed from the down
position). At node 1 the known ``x_0[i]`` moves to the bounds (:class:`fmu_src.mpc.qp.LtvMpcQp`).

The pattern is fixed at construction. The entries that change every sample (``-Ad_j``,
``-Bd_j`` and the keep-out normals) are located once in the CSC data array of ``A``, so
that a sample only writes values through these index maps (:class:`fmu_src.mpc.qp.LtvMpcQp`).
No solver here.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp


class QpLayout:
    """Offsets, row ranges, the constant matrix pattern and the index maps of the QP.

    Parameters
    ----------
    n_x, n_u, N : int
        State and input sizes, horizon steps.
    soft_index : sequence of int
        The state of each softened component.
    soft_scale : numpy.ndarray, shape (len(soft_index),)
        Units of one slack unit for each softened component.
    n_keepout : int
        Keep-out rows per node (``K``).
    pos_index : tuple of int
        The three state components the keep-out normals multiply (position).
    soft_rate : sequence of bool, optional
        Per softened component: it is the rate ``(x_j[i] - x_{j-1}[i]) / dt_{j-1}`` (True) or the
        state ``x_j[i]`` (False, the default for all).
    dt : numpy.ndarray, shape (N,), optional
        Step lengths of the grid, s; needed with a rate component.
    ad_mask, bd_mask : numpy.ndarray of bool, shapes (n_x, n_x) and (n_x, n_u), optional
        The entries of ``Ad_j`` and ``Bd_j`` the pattern holds (all by default); the others must be
        exact zeros of every sample (:func:`fmu_src.mpc.prediction.qp_pattern`).

    Attributes
    ----------
    n_soft : int
        Number of softened components (slacks per node).
    ix, iu, isl, ia : int
        Offsets of the states, inputs, state-bound slacks (node-major, ``isl + j * n_soft + k``
        for node ``j + 1`` and component ``k``) and keep-out slacks in ``z``.
    n_z, n_c : int
        Numbers of decision variables and constraint rows.
    r_dyn, r_u, r_soft, r_ko, r_slack : tuple of int
        ``(first, end)`` rows of the dynamics, input bounds, soft bounds, keep-out rows and
        slack bounds.
    A : scipy.sparse.csc_matrix, shape (n_c, n_z)
        The constraint matrix with its constant entries; the changing ones hold 1.0 (so that
        no structural entry is an explicit zero that a conversion could drop).
    pos_A : numpy.ndarray of int, shape (N - 1, n_x, n_x)
        Positions in ``A.data`` of ``-Ad_j`` for ``j = 1..N-1`` (``Ad_0`` acts on the known ``x_0``);
        -1 where ``ad_mask`` leaves the entry out.
    pos_B : numpy.ndarray of int, shape (N, n_x, n_u)
        Positions in ``A.data`` of ``-Bd_j``; -1 where ``bd_mask`` leaves the entry out.
    ad_mask, bd_mask : numpy.ndarray of bool, shapes (n_x, n_x) and (n_x, n_u)
    pos_K : numpy.ndarray of int, shape (N, K, 3)
        Positions in ``A.data`` of the keep-out normals.
    """

    def __init__(
        self,
        n_x: int,
        n_u: int,
        N: int,
        soft_index: np.ndarray,
        soft_scale: np.ndarray,
        n_keepout: int,
        pos_index: tuple[int, int, int] = (0, 1, 2),
        soft_rate: tuple[bool, ...] | None = None,
        dt: np.ndarray | None = None,
        ad_mask: np.ndarray | None = None,
        bd_mask: np.ndarray | None = None,
    ) -> None:
        self.n_x, self.n_u, self.N = n_x, n_u, N
        self.ad_mask = np.ones((n_x, n_x), bool) if ad_mask is None else np.asarray(ad_mask, bool)
        self.bd_mask = np.ones((n_x, n_u), bool) if bd_mask is None else np.asarray(bd_mask, bool)
        if self.ad_mask.shape != (n_x, n_x) or self.bd_mask.shape != (n_x, n_u):
            raise ValueError(f"ad_mask and bd_mask must have shapes ({n_x}, {n_x}) and ({n_x}, {n_u})")
        self.n_soft = n_soft = len(soft_index)
        rate = np.zeros(n_soft, bool) if soft_rate is None else np.asarray(soft_rate, bool)
        if rate.shape != (n_soft,):
            raise ValueError(f"soft_rate has {rate.size} entries; one per softened component ({n_soft}) expected")
        if rate.any() and (dt is None or np.shape(dt) != (N,) or not np.all(np.asarray(dt) > 0.0)):
            raise ValueError("a rate component needs the N positive step lengths dt")
        self.soft_rate = rate
        nX, nU = N * n_x, N * n_u
        self.n_ko = K = int(n_keepout)
        self.ix, self.iu, self.isl, self.ia = 0, nX, nX + nU, nX + nU + N * n_soft
        self.n_z = nX + nU + N * n_soft + N

        # Build the pattern with unique ids for the changing entries, then map the ids.
        rows, cols, vals = [], [], []
        dense_x = np.arange(n_x)
        dense_u = np.arange(n_u)
        ids_A = np.zeros((N, n_x, n_x), int)  # ids of -Ad_j entries (j >= 1)
        ids_B = np.zeros((N, n_x, n_u), int)
        next_id = 1
        placeholder: list[np.ndarray] = []

        def add(r, c, v, ids=None):
            """Entries with constant values ``v``, or placeholders numbered by ``ids``."""
            rows.append(np.ravel(r))
            cols.append(np.ravel(c))
            is_ph = ids is not None
            vals.append(np.ravel(ids if is_ph else v).astype(float))
            placeholder.append(np.full(vals[-1].size, is_ph))

        # Dynamics rows j*n_x .. : x_{j+1} - Ad_j x_j - Bd_j u_j = e_j
        for j in range(N):
            rr = j * n_x + dense_x
            add(rr, self.ix + j * n_x + dense_x, np.ones(n_x))  # +I on x_{j+1}
            if j >= 1:
                R_, C_ = np.meshgrid(rr, self.ix + (j - 1) * n_x + dense_x, indexing="ij")
                m = self.ad_mask
                ids_A[j][m] = next_id + np.arange(np.count_nonzero(m))
                next_id += np.count_nonzero(m)
                add(R_[m], C_[m], None, ids_A[j][m])
            R_, C_ = np.meshgrid(rr, self.iu + j * n_u + dense_u, indexing="ij")
            m = self.bd_mask
            ids_B[j][m] = next_id + np.arange(np.count_nonzero(m))
            next_id += np.count_nonzero(m)
            add(R_[m], C_[m], None, ids_B[j][m])
        r = N * n_x
        self.r_dyn = (0, r)
        # Input bounds.
        add(r + np.arange(nU), self.iu + np.arange(nU), np.ones(nU))
        self.r_u = (r, r + nU)
        r += nU
        # Soft state bounds: upper rows (y - sc s <= hi) then lower rows (y + sc s >= lo), with
        # y = x_j[i], or (x_j[i] - x_{j-1}[i]) / dt_{j-1} for a rate (x_0 is known: only x_1 at node 1).
        self.r_soft = (r, r + 2 * N * n_soft)
        for j in range(N):
            for k, (idx, sc) in enumerate(zip(soft_index, soft_scale)):
                ru = r + 2 * (j * n_soft + k)
                col_s = self.isl + j * n_soft + k
                on, coef = [self.ix + j * n_x + idx], [1.0]  # the columns of y and their coefficients
                if rate[k]:
                    coef = [1.0 / float(dt[j])]
                    if j >= 1:
                        on.append(self.ix + (j - 1) * n_x + idx)
                        coef.append(-1.0 / float(dt[j]))
                add([ru] * (len(on) + 1), [*on, col_s], [*coef, -sc])
                add([ru + 1] * (len(on) + 1), [*on, col_s], [*coef, sc])
        r += 2 * N * n_soft
        # Keep-out rows (j, i): n_ij' p_j + a_j >= b_ij, normals are placeholders.
        self.r_ko = (r, r + N * K)
        ids_K = np.zeros((N, K, 3), int)
        pos = np.asarray(pos_index, int)
        for j in range(N):
            for i in range(K):
                rr = r + j * K + i
                ids = next_id + np.arange(3)
                next_id += 3
                ids_K[j, i] = ids
                add([rr] * 3, self.ix + j * n_x + pos, None, ids)
                add([rr], [self.ia + j], [1.0])
        r += N * K
        # Slack non-negativity (both sets).
        n_sl = N * n_soft + N
        add(r + np.arange(n_sl), self.isl + np.arange(n_sl), np.ones(n_sl))
        self.r_slack = (r, r + n_sl)
        r += n_sl
        self.n_c = r

        rows_, cols_, vals_ = np.concatenate(rows), np.concatenate(cols), np.concatenate(vals)
        # A second matrix with the same pattern carries the placeholder ids (+0.5, so that no
        # entry is zero) to find where each id lands in the CSC data array.
        is_id = np.concatenate(placeholder)
        tag = np.where(is_id, vals_, 0).astype(int)
        data0 = np.where(is_id, 1.0, vals_)
        A = sp.csc_matrix((data0, (rows_, cols_)), shape=(self.n_c, self.n_z))
        A_tag = sp.csc_matrix((tag.astype(float) + 0.5, (rows_, cols_)), shape=(self.n_c, self.n_z))
        A.sort_indices()
        A_tag.sort_indices()
        assert np.array_equal(A.indices, A_tag.indices) and np.array_equal(A.indptr, A_tag.indptr)
        id_of_pos = np.floor(A_tag.data).astype(int)
        pos_of_id = np.full(next_id, -1)  # id 0: an entry the masks leave out
        pos_of_id[id_of_pos[id_of_pos > 0]] = np.nonzero(id_of_pos > 0)[0]
        self.pos_A = pos_of_id[ids_A[1:]] if N > 1 else np.zeros((0, n_x, n_x), int)
        self.pos_B = pos_of_id[ids_B]
        self.pos_K = pos_of_id[ids_K]
        self.A = A

    def cost_matrix(
        self,
        Q: np.ndarray,
        R: np.ndarray,
        P_N: np.ndarray,
        slack_weight: float | np.ndarray,
        keepout_slack_weight: float,
    ) -> sp.csc_matrix:
        """Upper triangle of the (constant) Hessian, shape (n_z, n_z).

        Parameters
        ----------
        Q : numpy.ndarray, shape (N, n_x)
            Diagonal state weights of nodes 1..N-1 (row N-1 is replaced by ``P_N``).
        R : numpy.ndarray, shape (N, n_u)
            Diagonal input weights.
        P_N : numpy.ndarray, shape (n_x, n_x)
            Terminal weight.
        slack_weight : float or numpy.ndarray, shape (n_soft,)
            Quadratic penalty of the state-bound slacks (per component).
        keepout_slack_weight : float
            Quadratic penalty of the keep-out slacks.
        """
        N = self.N
        blocks = [sp.diags(Q[:-1].ravel())] if N > 1 else []
        blocks.append(sp.csc_matrix(P_N))
        blocks.append(sp.diags(R.ravel()))
        if self.n_soft:
            blocks.append(sp.diags(np.tile(np.broadcast_to(slack_weight, (self.n_soft,)), N).astype(float)))
        blocks.append(sp.diags(np.full(N, keepout_slack_weight)))
        return sp.triu(sp.block_diag(blocks, format="csc"), format="csc")
