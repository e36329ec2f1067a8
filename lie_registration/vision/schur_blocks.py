"""
The blocks of the reduced camera system S and how to factorize it.

The compiled path of schur.py forms ``S = U - W V^-1 W^T`` as 9 x 9 blocks
(nc x nc) of the camera pairs that share a point, the lower triangle and
the diagonal (schur_kernels.reduced_blocks), and factorizes it as the
structure makes cheapest (``solver``):

* ``"dense"``: LAPACK's Cholesky of the full matrix (small S, or a band
  too wide to pay);
* ``"banded"``: LAPACK's banded Cholesky after reverse Cuthill-McKee
  ordering of the cameras (scipy.sparse.csgraph), when the band is at most
  BAND_FRACTION of S's size: streets and sequences, whose cameras share
  points only with their neighbours, cost ``n b^2`` instead of ``n^3 / 3``;
* ``"sparse"``: SuperLU beyond DENSE_LIMIT unknowns otherwise.

``assemble`` scatters the blocks into the solver's storage through index
arrays built once here.
"""

import numpy as np
import scipy.sparse
import scipy.sparse.csgraph

# Up to this many camera unknowns S may be a dense matrix (2000: 32 MB);
# beyond, banded or sparse (a 300-camera street: 1.5x faster with SuperLU).
DENSE_LIMIT = 2000
# S is factorized banded when its band (after reverse Cuthill-McKee) is
# at most this fraction of its size: n b^2 against the dense n^3 / 3.
BAND_FRACTION = 0.25
# Up to this many camera unknowns S is dense, its block pattern found by
# numpy (no ordering to look for).
BAND_MIN = 400


class Blocks:
    """The block pattern of S, its solver and the scatter indices."""

    def __init__(self, cam: np.ndarray, pt: np.ndarray, n_cam: int,
                 n_pts: int, nc: int):
        """Find the camera pairs that share a point; choose the solver."""
        self.n_cam, self.nc = n_cam, nc
        n = n_cam * nc
        row, col = _camera_pairs(cam, pt, n_cam, n_pts, n <= BAND_MIN)
        self.block_ptr = np.searchsorted(row, np.arange(n_cam + 1))
        self.block_col, self.block_row = col, row
        position, band = None, n
        if n > BAND_MIN:
            position = _bandwidth_order(row, col, n_cam)
            band = (int(np.max(np.abs(position[row] - position[col]))) + 1) \
                * nc - 1
        # Entry (r, s) of block b is S[i, j], i = row r of camera row[b].
        rr, ss = np.meshgrid(np.arange(nc), np.arange(nc), indexing="ij")
        if band <= BAND_FRACTION * n:
            self.solver, self.band = "banded", band
            self._band_indices(position[row][:, None, None] * nc + rr,
                               position[col][:, None, None] * nc + ss,
                               row == col, position)
            return
        i = (row[:, None, None] * nc + rr).ravel()
        j = (col[:, None, None] * nc + ss).ravel()
        self.solver = "dense" if n <= DENSE_LIMIT else "sparse"
        if self.solver == "dense":
            self.dense_index = i * n + j
        else:
            self._csc_indices(i, j, np.repeat(row != col, nc * nc))

    def _band_indices(self, i, j, diagonal_block, position) -> None:
        """Index LAPACK's lower band storage ``ab[i - j, j]`` (i >= j)."""
        n, nc = self.n_cam * self.nc, self.nc
        i, j = i.ravel(), j.ravel()
        diagonal = np.repeat(diagonal_block, nc * nc)
        lower = i >= j
        mirror = ~lower & ~diagonal    # a block above: its transpose below
        self.band_src = np.flatnonzero(lower)
        self.band_dst = (i - j)[lower] * n + j[lower]
        self.band_src_t = np.flatnonzero(mirror)
        self.band_dst_t = (j - i)[mirror] * n + i[mirror]
        # Unknown k of camera c sits at row band_rows[c nc + k] of the band.
        self.band_rows = (position[:, None] * nc + np.arange(nc)).ravel()

    def _csc_indices(self, i, j, off_diagonal) -> None:
        """Index a full symmetric CSC matrix (lower blocks and mirrors)."""
        n = self.n_cam * self.nc
        self.csc_src = np.concatenate([np.arange(len(i)),
                                       np.flatnonzero(off_diagonal)])
        rows = np.concatenate([i, j[off_diagonal]])
        cols = np.concatenate([j, i[off_diagonal]])
        uniq, self.csc_dst = np.unique(cols * n + rows, return_inverse=True)
        self.csc_indices = (uniq % n).astype(np.int32)
        self.csc_indptr = np.searchsorted(uniq // n, np.arange(n + 1)
                                          ).astype(np.int32)

    def assemble(self, blocks: np.ndarray):
        """Return S from its lower blocks in the form ``solver`` factorizes."""
        n = self.n_cam * self.nc
        flat = blocks.ravel()
        if self.solver == "dense":
            s = np.zeros(n * n)
            s[self.dense_index] = flat
            return s.reshape(n, n)
        if self.solver == "banded":
            ab = np.zeros((self.band + 1) * n)
            ab[self.band_dst] = flat[self.band_src]
            ab[self.band_dst_t] = flat[self.band_src_t]
            return ab.reshape(self.band + 1, n)
        data = np.bincount(self.csc_dst, weights=flat[self.csc_src],
                           minlength=len(self.csc_indices))
        return scipy.sparse.csc_matrix(
            (data, self.csc_indices, self.csc_indptr), shape=(n, n))


def _camera_pairs(cam, pt, n_cam: int, n_pts: int, small: bool):
    """Return (row, col), row >= col, of the cameras sharing a point."""
    if small:                         # numpy's dense product suffices
        seen = np.zeros((n_cam, n_pts))
        seen[cam, pt] = 1.0
        row, col = np.nonzero(np.tril(seen @ seen.T))
    else:
        seen = scipy.sparse.csr_matrix((np.ones(len(cam)), (cam, pt)),
                                       shape=(n_cam, n_pts))
        pairs = (seen @ seen.T).tocoo()
        low = pairs.row >= pairs.col
        order = np.lexsort((pairs.col[low], pairs.row[low]))
        row, col = pairs.row[low][order], pairs.col[low][order]
    return row.astype(np.int64), col.astype(np.int64)


def _bandwidth_order(row, col, n_cam: int) -> np.ndarray:
    """Return each camera's position in the reverse Cuthill-McKee order."""
    adj = scipy.sparse.csr_matrix((np.ones(len(row)), (row, col)),
                                  shape=(n_cam, n_cam))
    perm = scipy.sparse.csgraph.reverse_cuthill_mckee(
        adj + adj.T, symmetric_mode=True).astype(np.int64)
    position = np.empty(n_cam, dtype=np.int64)
    position[perm] = np.arange(n_cam)
    return position
