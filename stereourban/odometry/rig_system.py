"""The sparse normal equations of the rig's self-calibration (``rig.py``): a segment's keyframes,
its points and the right lens's rotation, with the points eliminated (Schur complement).

Frames couple only through the points they share (a band along the walk) and through the rig's
three angles, so the reduced camera system is assembled sparse and factorised by ``splu``: its
cost grows with the frames, not with their cube (a 60 s clip at 10 Hz has 600 frames).
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import bmat as sparse_bmat
from scipy.sparse import bsr_matrix, csr_matrix
from scipy.sparse.linalg import splu

from .ba import Problem, inv3, rotation_jacobian


def centres(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Camera centres -R^T t of world-to-camera rotations (F, 3, 3) and translations (F, 3)."""
    return -np.einsum("fji,fj->fi", R, t)


class System:
    """The segment's observations and the sparse bookkeeping of its normal equations."""

    def __init__(self, K, baseline, obs_frame, obs_point, uv_l, uv_r, has_r, F, P, motion):
        self.prob = Problem(K, baseline, obs_frame, obs_point, uv_l, uv_r, has_r, F, P, motion, pairs=False)
        pr = self.prob
        self.F, self.P, self.n = F, P, len(pr.f)
        # (point, keyframe) pairs: one per left observation; a right one shares its left one's
        key = pr.p * F + pr.f
        uniq, self.pair_of = np.unique(key, return_inverse=True)
        self.Q = len(uniq)
        self.pair_p, self.pair_f = uniq // F, uniq % F
        self.sum_by_pair = csr_matrix((np.ones(self.n), (self.pair_of, np.arange(self.n))), shape=(self.Q, self.n))
        self.pairs_by_point = csr_matrix((np.ones(self.Q), (self.pair_p, np.arange(self.Q))), shape=(P, self.Q))
        self.right = np.arange(pr.n_left, self.n)
        # the sparse layout of the (6F x 3P) camera-point matrix: block q at (6 f, 3 p)
        i6, j3 = np.meshgrid(np.arange(6), np.arange(3), indexing="ij")
        self.cp_rows = (6 * self.pair_f[:, None, None] + i6).ravel()
        self.cp_cols = (3 * self.pair_p[:, None, None] + j3).ravel()

    def normal(self, R, t, X, rot, w):
        """Damping-free blocks of the normal equations at (R, t, X, rot) with weights ``w``."""
        pr, F, P = self.prob, self.F, self.P
        pr.right_rot = rot
        res, Jc, Jp, Jproj, Y = pr.linearise(R, t, X, projected=True)
        r = self.right
        Jg = np.zeros((self.n, 2, 3))
        Jg[r] = rotation_jacobian(Y[r], Jproj[r])  # d pixel / d w: the rotation applied last, exp(dw) R
        Jw = Jc * w[:, None, None]
        Hcc, gc = np.empty((F, 6, 6)), np.empty((F, 6))
        for k, rows in enumerate(pr.rows):
            A = Jw[rows].reshape(-1, 6)
            Hcc[k], gc[k] = A.T @ Jc[rows].reshape(-1, 6), A.T @ res[rows].ravel()
        Jpw = Jp * w[:, None, None]
        Hpp = np.asarray(pr.sum_by_point @ np.einsum("nki,nkj->nij", Jpw, Jp).reshape(self.n, 9)).reshape(P, 3, 3)
        gp = np.asarray(pr.sum_by_point @ np.einsum("nki,nk->ni", Jpw, res))
        Hcp = np.asarray(self.sum_by_pair @ np.einsum("nki,nkj->nij", Jw, Jp).reshape(self.n, 18)).reshape(self.Q, 6, 3)
        Jgw = Jg[r] * w[r, None, None]
        Hgg = np.einsum("nki,nkj->ij", Jgw, Jg[r])
        gg = np.einsum("nki,nk->i", Jgw, res[r])
        Hcg = np.zeros((F, 6, 3))
        np.add.at(Hcg, pr.f[r], np.einsum("nki,nkj->nij", Jw[r], Jg[r]))
        Hpg = np.zeros((P, 3, 3))
        np.add.at(Hpg, pr.p[r], np.einsum("nki,nkj->nij", Jpw[r], Jg[r]))
        return res, dict(Hcc=Hcc, gc=gc, Hpp=Hpp, gp=gp, Hcp=Hcp, Hgg=Hgg, gg=gg, Hcg=Hcg, Hpg=Hpg,
                         res=res, Jc=Jc, Jp=Jp, Jg=Jg, w=w)  # (the linearisation itself: cluster_scores, rhs_of)

    def reduced(self, N: dict, lam: float, prior_info: np.ndarray, prior_grad: np.ndarray):
        """The camera + rig system with the points eliminated: (A sparse (6F + 3)^2, b, the points'
        inverse blocks for the back-substitution)."""
        F, P = self.F, self.P
        Hcc, Hpp, Hgg = N["Hcc"].copy(), N["Hpp"].copy(), N["Hgg"] + prior_info
        for H, m in ((Hcc, 6), (Hpp, 3)):
            i = np.arange(m)
            H[:, i, i] = H[:, i, i] * (1 + lam) + 1e-9
        Hgg = Hgg + np.diag(np.diag(Hgg)) * lam + 1e-12 * np.eye(3)
        gg = N["gg"] + prior_grad
        Hpp_inv = inv3(Hpp)
        Hcp, Hpg, gp = N["Hcp"], N["Hpg"], N["gp"]
        Yq = Hcp @ Hpp_inv[self.pair_p]  # (Q, 6, 3): Hcp Hpp^-1
        Ysp = csr_matrix((Yq.ravel(), (self.cp_rows, self.cp_cols)), shape=(6 * F, 3 * P))
        Hsp = csr_matrix((Hcp.ravel(), (self.cp_rows, self.cp_cols)), shape=(6 * F, 3 * P))
        # sparse: frames couple only through the points they share (a band along the walk) and
        # through the rig (the last 3 rows and columns), so a factorisation grows with the frames,
        # not with their cube (a 60 s clip at 10 Hz has 600 frames)
        Scg = N["Hcg"].copy()
        np.add.at(Scg, self.pair_f, -(Yq @ Hpg[self.pair_p]))
        PinvG = Hpp_inv @ Hpg  # (P, 3, 3)
        Agg = Hgg - np.einsum("pki,pkj->ij", Hpg, PinvG)
        Acc = (bsr_matrix((Hcc, np.arange(F), np.arange(F + 1)), shape=(6 * F, 6 * F)) - Ysp @ Hsp.T).tocsr()
        Acg = csr_matrix(Scg.reshape(6 * F, 3))
        A = sparse_bmat([[Acc, Acg], [Acg.T, csr_matrix(Agg)]], format="csc")
        return A, self._rhs(Yq, PinvG, N["gc"], gp, gg), Hpp_inv

    def _rhs(self, Yq, PinvG, gc, gp, gg) -> np.ndarray:
        """The reduced right-hand side (6F + 3,) of the gradients of the cameras (F, 6), the points
        (P, 3) and the rig (3,): the points eliminated through Yq = Hcp Hpp^-1 and PinvG = Hpp^-1 Hpg."""
        bc = gc.copy()
        np.add.at(bc, self.pair_f, -(Yq @ gp[self.pair_p][:, :, None])[:, :, 0])
        return -np.concatenate([bc.ravel(), gg - np.einsum("pki,pk->i", PinvG, gp)])

    def rhs_of(self, N: dict, Hpp_inv: np.ndarray, e: np.ndarray) -> np.ndarray:
        """The reduced right-hand side a change ``e`` (n, 2) of the residuals makes at the
        linearisation ``N`` (``normal``'s blocks, with its weights): solved with the reduced matrix,
        the Gauss-Newton step the changed observations would take the solution by."""
        pr = self.prob
        we = e * N["w"][:, None]
        gc = np.zeros((self.F, 6))
        np.add.at(gc, pr.f, np.einsum("nki,nk->ni", N["Jc"], we))
        gp = np.asarray(pr.sum_by_point @ np.einsum("nki,nk->ni", N["Jp"], we))
        gg = np.einsum("nki,nk->i", N["Jg"], we)
        return self._rhs(N["Hcp"] @ Hpp_inv[self.pair_p], Hpp_inv @ N["Hpg"], gc, gp, gg)

    def cluster_scores(self, N: dict, Hpp_inv: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        """Each point's share of the reduced gradient (the points eliminated), along the columns of
        ``dirs`` ((6F + 3, k): directions in the camera + rig space): (P, k). Their outer products
        summed are the meat of a sandwich covariance clustered by point, which holds whatever a
        point's observations share (its stereo match's bias persists over every frame that sees
        it), where the textbook covariance takes every observation as independent. ``N``:
        ``normal``'s blocks at the solution."""
        pr, F = self.prob, self.F
        Jc, Jg = N["Jc"], N["Jg"]
        wr = N["res"] * N["w"][:, None]  # (n, 2): the M-estimator's score per residual
        dc, dg = dirs[:6 * F].reshape(F, 6, -1), dirs[6 * F:]
        v = np.einsum("nk,nkj,njc->nc", wr, Jc, dc[pr.f]) + np.einsum("nk,nkj,jc->nc", wr, Jg, dg)
        out = np.asarray(pr.sum_by_point @ v)
        # minus the points' own gradient carried into the cameras and the rig (zero at the optimum)
        Pg = (Hpp_inv @ N["gp"][:, :, None])[:, :, 0]  # (P, 3)
        corr = np.einsum("qij,qj->qi", N["Hcp"], Pg[self.pair_p])  # (Q, 6)
        out -= np.asarray(self.pairs_by_point @ np.einsum("qi,qic->qc", corr, dc[self.pair_f]))
        out -= np.einsum("pji,pj,ic->pc", N["Hpg"], Pg, dg)
        return out

    def back_substitute(self, N, Hpp_inv, dc, dg):
        """The points' steps from the cameras' and the rig's."""
        t = -N["gp"] - np.einsum("pij,j->pi", N["Hpg"], dg)
        contrib = np.einsum("qji,qj->qi", N["Hcp"], dc[self.pair_f])  # Hcp^T dc per pair
        t -= np.asarray(self.pairs_by_point @ contrib)
        return (Hpp_inv @ t[:, :, None])[:, :, 0]


def solve(A, keep: np.ndarray, b: np.ndarray) -> np.ndarray:
    """A[keep, keep]^-1 b for the sparse reduced system (the gauge's rows and columns left out)."""
    idx = np.flatnonzero(keep)
    return splu(A[idx][:, idx].tocsc()).solve(b)


def scale_gradient(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """d(least-squares scale of the keyframe centres) / d(pose updates): (6F,). A centre is
    c = -R^T t; with R = exp(dtheta) R, t + dt: dc = -R^T [t]x dtheta - R^T dt."""
    c = centres(R, t)
    a = c - c.mean(0)
    D = float((a * a).sum())
    if D <= 1e-12:
        return np.zeros(6 * len(R))
    a = a / D
    g = np.zeros((len(R), 6))
    tx = np.zeros((len(R), 3, 3))
    tx[:, 0, 1], tx[:, 0, 2], tx[:, 1, 0] = -t[:, 2], t[:, 1], t[:, 2]
    tx[:, 1, 2], tx[:, 2, 0], tx[:, 2, 1] = -t[:, 0], -t[:, 1], t[:, 0]
    RT = R.transpose(0, 2, 1)
    g[:, :3] = np.einsum("fi,fij->fj", a, -RT @ tx)
    g[:, 3:] = np.einsum("fi,fij->fj", a, -RT)
    return g.ravel()


def centre_scale(T_new: np.ndarray, T_old: np.ndarray) -> float:
    """Least-squares scale of the new keyframe centres against the old ones (both start at the gauge)."""
    c_new, c_old = centres(T_new[:, :3, :3], T_new[:, :3, 3]), centres(T_old[:, :3, :3], T_old[:, :3, 3])
    a, b = c_new - c_new.mean(0), c_old - c_old.mean(0)
    D = float((b * b).sum())
    return float((a * b).sum() / D) if D > 1e-12 else 1.0
