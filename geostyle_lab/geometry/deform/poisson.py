"""Prefactored Poisson solve from per-face Jacobians to vertices, differentiable (docs/method.md §5).

The deformation ``phi: (W, 3)`` of a welded mesh is the least-squares integration of per-face
Jacobians ``J: (F, 3, 3)`` (``J[f, d, a] = ∂phi_d/∂x_a``, so ``phi = A x`` has ``J_f = A``)::

    phi* = argmin_phi  Σ_f area_f ‖∇_f phi - J_f‖²      <=>      L phi = Gᵀ M vec(J)

with ``L = Gᵀ M G`` (see ``operators.py``). ``L`` is singular: constants on every connected
component are in its null space. The official code pins a single vertex, which leaves ``L``
singular ("matrix is not positive definite") on meshes with several components. Here one vertex
per component is pinned (:func:`connected_components`, :func:`pinned_system`): its row and column
are replaced by the identity and its right-hand side by 0, which makes the matrix positive
definite. Because every component's right-hand side sums to zero (``Gᵀ`` of a per-face field is
orthogonal to constants), this gives the exact least-squares minimiser up to one translation per
component, which :meth:`PoissonSolver.vertices` then fixes:

- ``center="component"`` (default): each component is translated so that its centroid (the mean
  of its welded vertices) equals its source centroid. Identity Jacobians reproduce the source.
- ``center="mean"``: the official code's choice, one global translation (the official code
  mean-centres the result; here the mean is kept at the source mean so identity reproduces the
  source; on a source with mean at the origin they coincide). Components keep the placement that
  the pins give them: each component's pinned vertex before the global shift stays at its
  source position.

The pinned matrix is factored once (sparse Cholesky from cholespy, on CPU or CUDA tensors, float32
or float64; or scipy's sparse LU as a fallback) and reused every step. The solve is a
``torch.autograd.Function`` whose backward is a second solve with the same factor (the pinned
matrix is symmetric). The vertices are computed as ``source + solve(Gᵀ M vec(J) - Gᵀ M vec(I))``,
the displacement from the source, so identity Jacobians give the source exactly even in float32.

See notebooks/03_jacobian_deformer.ipynb.
"""

from __future__ import annotations

import atexit
import warnings
import weakref

import numpy as np
import scipy.sparse as sp
import scipy.sparse.csgraph as csgraph
import scipy.sparse.linalg as spla
import torch

try:  # a core dependency, but the solve falls back to scipy where it is not installed (backend "auto")
    import cholespy
except ImportError:  # pragma: no cover - cholespy is in the lock
    cholespy = None

from geostyle_lab.errors import ConfigError, ShapeError
from geostyle_lab.geometry.deform.operators import DEGENERATE_EPS, as_mesh_arrays, discrete_operators

BACKENDS = ("auto", "cholespy", "scipy", "spsolve")
"""Solver backends: ``cholespy`` (sparse Cholesky, CPU and CUDA), ``scipy`` (sparse LU factor,
CPU; CUDA tensors go through the CPU), ``spsolve`` (no factor: ``scipy.sparse.linalg.spsolve``
every call, a slow reference for benchmarks), ``auto`` (cholespy when importable, else scipy)."""

CENTERS = ("component", "mean")


def connected_components(num_vertices: int, faces) -> tuple[int, np.ndarray]:
    """Connected components of the vertex graph of ``faces``: ``(count, labels (V,) int64)``.

    Vertices sharing a face are connected (a bowtie vertex joins its fans); a vertex used by no
    face is a component of its own. Pass only the non-degenerate faces to get the components of
    the Laplacian's null space.
    """
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    rows = f[:, [0, 1, 2]].ravel()
    cols = f[:, [1, 2, 0]].ravel()
    graph = sp.coo_matrix((np.ones(len(rows), dtype=np.int8), (rows, cols)), shape=(num_vertices,) * 2)
    count, labels = csgraph.connected_components(graph, directed=False)
    return int(count), labels.astype(np.int64)


def component_pins(labels: np.ndarray) -> np.ndarray:
    """The pinned vertex of every component: its lowest vertex index, ``(C,)`` int64."""
    _, first = np.unique(labels, return_index=True)
    return first.astype(np.int64)


def pinned_system(lap: sp.spmatrix, pins: np.ndarray) -> sp.csr_matrix:
    """``L`` with the rows and columns of ``pins`` replaced by the identity: CSR, symmetric.

    Solving it with zero right-hand side at the pins fixes ``phi[pins] = 0`` and leaves the
    other unknowns as the minimiser of the Poisson energy; positive definite when every
    connected component has a pin.
    """
    n = lap.shape[0]
    free = np.ones(n)
    free[pins] = 0.0
    keep = sp.diags(free)
    out = (keep @ lap @ keep + sp.diags(1.0 - free)).tocsr()
    out.eliminate_zeros()
    out.sort_indices()
    return out


def component_shift(x: torch.Tensor, labels: torch.Tensor, counts: torch.Tensor) -> torch.Tensor:
    """Mean of ``x: (W, k)`` over each component, gathered back per vertex: ``(W, k)``.

    ``labels: (W,)`` int64 component of each vertex, ``counts: (C,)`` vertices per component.
    """
    sums = x.new_zeros(len(counts), x.shape[1]).index_add_(0, labels, x)
    return (sums / counts[:, None].to(x.dtype))[labels]


def rhs_operator(vertices, faces, eps: float = DEGENERATE_EPS) -> sp.csr_matrix:
    """``Gᵀ M`` laid out for Jacobians: CSR ``(3W, 9F)`` float64.

    ``(rhs_operator @ J.reshape(-1)).reshape(W, 3) = Gᵀ M vec(J)`` for ``J: (F, 3, 3)`` with
    ``J[f, d, a] = ∂phi_d/∂x_a``: entry ``[(v, d), (f, d, a)] = (Gᵀ M)[v, 3 f + a]``, the
    Kronecker product of ``Gᵀ M`` with the 3×3 identity over the output coordinate ``d``.
    """
    return _kron_rhs(discrete_operators(vertices, faces, eps).grad_t_mass)


def _kron_rhs(gtm: sp.csr_matrix) -> sp.csr_matrix:
    """:func:`rhs_operator` from ``Gᵀ M`` (W, 3F) CSR with sorted indices, built directly in CSR.

    Row ``3 v + d`` has row ``v``'s entries at columns ``9 f + 3 d + a`` (for ``3 f + a``): still
    sorted, so no sort of the 27F entries is needed.
    """
    num_vertices, num_cols = gtm.shape
    counts = np.diff(gtm.indptr)  # entries per row of Gᵀ M
    indptr = np.zeros(3 * num_vertices + 1, dtype=np.int64)
    np.cumsum(np.repeat(counts, 3), out=indptr[1:])
    row = np.repeat(np.arange(num_vertices), counts)  # row of each entry
    offset = np.arange(gtm.nnz) - gtm.indptr[row]  # position of each entry in its row
    base = 9 * (gtm.indices // 3) + gtm.indices % 3
    indices = np.empty(3 * gtm.nnz, dtype=np.int64)
    data = np.empty(3 * gtm.nnz)
    for d in range(3):
        pos = indptr[3 * row + d] + offset
        indices[pos] = base + 3 * d
        data[pos] = gtm.data
    return sp.csr_matrix((data, indices, indptr), shape=(3 * num_vertices, 3 * num_cols))


class _SparseLinear(torch.autograd.Function):
    """``y = A x`` for a constant sparse ``A``; the backward is ``Aᵀ g`` (``a_t`` stored).

    ``a``/``a_t`` are scipy CSR matrices for CPU tensors (a single-threaded product: torch's CSR
    product opens a thread pool region on every call, which stalls for milliseconds when other
    processes hold the cores) and torch CSR tensors for CUDA tensors.
    """

    @staticmethod
    def forward(ctx, x: torch.Tensor, a, a_t) -> torch.Tensor:
        ctx.a, ctx.a_t = a, a_t
        if isinstance(a, torch.Tensor):
            return torch.mv(a, x)
        return torch.from_numpy(np.asarray(a @ x.detach().contiguous().numpy(), dtype=a.dtype))

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        return _SparseLinear.apply(grad.contiguous(), ctx.a_t, ctx.a), None, None


class _PinnedSolve(torch.autograd.Function):
    """``x = Ã⁻¹ P b`` (``Ã`` the pinned matrix, ``P`` zeroes the pinned rows).

    ``Ã⁻¹ P = P Ã⁻¹`` is symmetric, so the backward is the same solve of the incoming gradient;
    it calls the Function again, so double backward works too.
    """

    @staticmethod
    def forward(ctx, b: torch.Tensor, solver: PoissonSolver) -> torch.Tensor:
        ctx.solver = solver
        return solver._solve_raw(b)

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        return _PinnedSolve.apply(grad, ctx.solver), None


class PoissonSolver:
    """Jacobians -> vertices on a welded mesh, with a prefactored pinned Laplacian.

    Args:
        vertices: (W, 3) source vertices of the welded mesh (numpy or torch; used in float64).
        faces: (F, 3) int64 faces into ``vertices``.
        backend: one of :data:`BACKENDS`.
        eps: degenerate-face threshold (see ``operators.py``).

    Attributes:
        laplacian: (W, W) CSR ``Gᵀ M G``. ``matrix``: the pinned CSR matrix that is factored.
        labels: (W,) component of every vertex; ``pins``: the pinned vertices (the fixed ones, and
        the lowest vertex of every component without a fixed vertex).
        degenerate: (F,) bool faces with zero weight.
        fixed: (W,) bool vertices held exactly at their source position (Dirichlet constraints,
        for localized edits); ``anchored``: (C,) bool components holding a fixed vertex.

    ``fixed`` (constructor): optional (W,) bool mask or index array of vertices that keep their
    source position exactly; the free vertices then minimise the Poisson energy with those
    held, and an anchored component gets no centring translation.

    The factor (and the torch constants) for a ``(device, dtype)`` are built on first use and
    cached; :meth:`factor` builds them eagerly. See notebooks/03_jacobian_deformer.ipynb.
    """

    def __init__(self, vertices, faces, *, backend: str = "auto", eps: float = DEGENERATE_EPS, fixed=None):
        if backend not in BACKENDS:
            raise ConfigError(f"solver backend must be one of {', '.join(BACKENDS)}; got {backend!r}")
        v, f = as_mesh_arrays(vertices, faces)
        self.backend = _resolve_backend(backend)
        self.source = v
        self.faces = f
        self.num_vertices, self.num_faces = len(v), len(f)
        ops = discrete_operators(v, f, eps)
        self.degenerate = ops.degenerate
        self.num_components, self.labels = connected_components(len(v), f[~self.degenerate])
        self.fixed = _fixed_mask(fixed, len(v))
        # components holding a fixed vertex are anchored by it: no pin of their own, no shift
        self.anchored = np.zeros(self.num_components, dtype=bool)
        self.anchored[self.labels[self.fixed]] = True
        free_pins = component_pins(self.labels)
        free_pins = free_pins[~self.anchored[self.labels[free_pins]]]
        self.pins = np.union1d(np.nonzero(self.fixed)[0], free_pins).astype(np.int64)
        self.laplacian = ops.laplacian
        self.matrix = pinned_system(self.laplacian, self.pins)
        self.rhs_operator = _kron_rhs(ops.grad_t_mass)  # (3W, 9F)
        self._factors: dict = {}
        self._tensors: dict = {}

    # --- building blocks -----------------------------------------------------------------------

    def factor(self, device=None, dtype: torch.dtype = torch.float32):
        """Build (or fetch) the factor for ``(device, dtype)``; returns the backend's factor object."""
        key = _key(torch.device("cpu") if device is None else torch.device(device), dtype)
        if key not in self._factors:
            self._factors[key] = _make_factor(self.backend, self.matrix, key)
            _track(self)
        return self._factors[key]

    def tensors(self, device=None, dtype: torch.dtype = torch.float32) -> dict:
        """The constants for ``(device, dtype)``, cached: ``source (W, 3)``, ``rhs_identity (W, 3)``,
        ``labels (W,)``, ``counts (C,)``, ``pins (C,)`` tensors, and ``rhs``/``rhs_t``
        (:func:`rhs_operator` and its transpose: scipy CSR of ``dtype`` on CPU, torch CSR on CUDA)."""
        key = _key(torch.device("cpu") if device is None else torch.device(device), dtype)
        if key not in self._tensors:
            dev = key[0]
            labels = torch.as_tensor(self.labels, device=dev)
            self._tensors[key] = {
                "source": torch.as_tensor(self.source, dtype=dtype, device=dev),
                "rhs": _sparse_for(self.rhs_operator, dtype, dev),
                "rhs_t": _sparse_for(self.rhs_operator.T.tocsr(), dtype, dev),
                "labels": labels,
                "counts": torch.bincount(labels, minlength=self.num_components),
                "pins": torch.as_tensor(self.pins, device=dev),
                "free_component": torch.as_tensor(~self.anchored, device=dev),
            }
            # Gᵀ M vec(I) (= L @ source): subtracted so that the solve yields the displacement.
            eye = torch.eye(3, dtype=dtype, device=dev).repeat(self.num_faces, 1, 1)
            self._tensors[key]["rhs_identity"] = self.rhs(eye).detach()
        return self._tensors[key]

    def rhs(self, jacobians: torch.Tensor) -> torch.Tensor:
        """``Gᵀ M vec(J)``: (W, 3) from ``jacobians: (F, 3, 3)``; differentiable.

        One sparse matrix-vector product with :func:`rhs_operator` on the Jacobians' memory
        layout (no transpose copy); its backward is the product with the stored transpose.
        """
        _check_jacobians(jacobians, self.num_faces)
        t = self.tensors(jacobians.device, jacobians.dtype)
        return _SparseLinear.apply(jacobians.reshape(-1), t["rhs"], t["rhs_t"]).view(self.num_vertices, 3)

    def solve(self, b: torch.Tensor) -> torch.Tensor:
        """Solve the pinned system for ``b: (W,)`` or ``(W, k)``; pinned rows of ``b`` are ignored and
        the result is 0 there. Differentiable (backward: the same solve). Float32 or float64."""
        if b.shape[0] != self.num_vertices or b.ndim not in (1, 2):
            raise ShapeError(f"b must be (W,) or (W, k) with W = {self.num_vertices}, got {tuple(b.shape)}")
        if b.dtype not in (torch.float32, torch.float64):
            raise ValueError(f"b must be float32 or float64, got {b.dtype}")
        return _PinnedSolve.apply(b, self)

    def vertices(self, jacobians: torch.Tensor, center: str = "component") -> torch.Tensor:
        """Deformed welded vertices (W, 3) from ``jacobians: (F, 3, 3)``; see the module docstring
        for ``center``. Identity Jacobians return the source; ``J_f = A`` everywhere returns
        ``A @ v`` up to the translation that ``center`` chooses."""
        if center not in CENTERS:
            raise ConfigError(f"center must be one of {', '.join(CENTERS)}; got {center!r}")
        t = self.tensors(jacobians.device, jacobians.dtype)
        d = self.solve(self.rhs(jacobians) - t["rhs_identity"])  # displacement from the source, 0 at the pins
        if self.anchored.any():  # fixed vertices: no translation where they hold the component
            if center == "mean":
                return t["source"] + d
            shift = component_shift(d, t["labels"], t["counts"])
            shift = shift * t["free_component"][t["labels"]][:, None].to(d.dtype)
        elif center == "mean" or self.num_components == 1:
            shift = d.mean(0, keepdim=True)
        else:
            shift = component_shift(d, t["labels"], t["counts"])
        return t["source"] + (d - shift)

    def __getstate__(self) -> dict:
        """Pickling and ``copy.deepcopy`` drop the cached factors and tensors (rebuilt on use)."""
        state = self.__dict__.copy()
        state["_factors"], state["_tensors"] = {}, {}
        return state

    # --- raw solve ---------------------------------------------------------------------------

    def _solve_raw(self, b: torch.Tensor) -> torch.Tensor:
        """``Ã⁻¹ P b`` without autograd."""
        t = self.tensors(b.device, b.dtype)
        squeeze = b.ndim == 1
        rhs = b.detach().reshape(self.num_vertices, -1).clone(memory_format=torch.contiguous_format)
        rhs[t["pins"]] = 0.0
        factor = self.factor(b.device, b.dtype)
        if self.backend == "cholespy":
            x = torch.empty_like(rhs)
            if b.device.type == "cpu":
                factor.solve(rhs.numpy(), x.numpy())
            elif rhs.shape[1] <= 128:
                factor.solve(rhs, x)
            else:  # cholespy's CUDA solve takes at most 128 right-hand sides at a time
                for start in range(0, rhs.shape[1], 128):
                    part = rhs[:, start : start + 128].contiguous()
                    x_part = torch.empty_like(part)
                    factor.solve(part, x_part)
                    x[:, start : start + 128] = x_part
        else:
            x_np = factor(rhs.cpu().numpy().astype(np.float64))
            x = torch.as_tensor(np.asarray(x_np).reshape(rhs.shape), dtype=b.dtype, device=b.device)
        return x.reshape(-1) if squeeze else x


def poisson_solve(
    vertices, faces, jacobians: torch.Tensor, *, center: str = "component", backend: str = "auto"
):
    """One-shot ``PoissonSolver(vertices, faces).vertices(jacobians)``: (W, 3) deformed vertices.

    Builds and factors the system on every call: in a loop, keep a :class:`PoissonSolver` (or a
    ``JacobianField``) instead. ``vertices``/``faces`` describe a welded mesh.
    """
    return PoissonSolver(vertices, faces, backend=backend).vertices(jacobians, center=center)


# --- helpers -------------------------------------------------------------------------------------


_LIVE_SOLVERS: weakref.WeakSet = weakref.WeakSet()
_ATEXIT_REGISTERED = False


def _track(solver: PoissonSolver) -> None:
    """Remember ``solver`` so that its factors are freed at interpreter exit.

    Autograd graphs that outlive the script (a global ``v = field.vertices()``) keep the solver
    alive past the end of the program; without this, nanobind reports the cholespy factor
    as leaked when Python shuts down.
    """
    global _ATEXIT_REGISTERED
    _LIVE_SOLVERS.add(solver)
    if not _ATEXIT_REGISTERED:
        atexit.register(_release_factors)
        _ATEXIT_REGISTERED = True


def _release_factors() -> None:
    for solver in list(_LIVE_SOLVERS):
        solver._factors.clear()


def _fixed_mask(fixed, num_vertices: int) -> np.ndarray:
    """(W,) bool from None, a (W,) bool mask or an index array."""
    if fixed is None:
        return np.zeros(num_vertices, dtype=bool)
    m = fixed.detach().cpu().numpy() if isinstance(fixed, torch.Tensor) else np.asarray(fixed)
    if m.dtype == np.bool_:
        if m.shape != (num_vertices,):
            raise ShapeError(f"fixed must be a ({num_vertices},) bool mask, got shape {m.shape}")
        return m.copy()
    if m.size and (not np.issubdtype(m.dtype, np.integer) or m.min() < 0 or m.max() >= num_vertices):
        raise ConfigError(f"fixed indices must be integers in [0, {num_vertices})")
    out = np.zeros(num_vertices, dtype=bool)
    out[m.astype(np.int64).reshape(-1)] = True
    return out


def _key(device: torch.device, dtype: torch.dtype) -> tuple[torch.device, torch.dtype]:
    if dtype not in (torch.float32, torch.float64):
        raise ConfigError(f"the Poisson solve works in float32 or float64, got {dtype}")
    if device.type == "cuda" and device.index is None:
        device = torch.device("cuda", torch.cuda.current_device())
    return device, dtype


def _resolve_backend(backend: str) -> str:
    if backend == "auto":
        return "scipy" if cholespy is None else "cholespy"
    if backend == "cholespy" and cholespy is None:
        raise ConfigError("solver backend 'cholespy' needs the cholespy package installed")
    return backend


def _make_factor(backend: str, matrix: sp.csr_matrix, key):
    """The backend's factor of ``matrix`` for ``key = (device, dtype)``.

    cholespy: a CholeskySolverF/D on the key's device. scipy: a function ``b -> x`` (float64
    numpy) from a sparse LU of the symmetric matrix (device-independent). spsolve: ``b -> x`` with
    an unfactored ``spsolve`` per call.
    """
    device, dtype = key
    if backend == "cholespy":
        cls = cholespy.CholeskySolverF if dtype == torch.float32 else cholespy.CholeskySolverD
        indptr = matrix.indptr.astype(np.int32)
        indices = matrix.indices.astype(np.int32)
        data = matrix.data.astype(np.float64)
        if device.type == "cpu":
            return cls(matrix.shape[0], indptr, indices, data, cholespy.MatrixType.CSR)
        as_t = lambda a: torch.as_tensor(a, device=device)  # noqa: E731
        return cls(matrix.shape[0], as_t(indptr), as_t(indices), as_t(data), cholespy.MatrixType.CSR)
    if backend == "scipy":
        lu = spla.splu(
            matrix.tocsc(), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True}
        )
        return lu.solve
    csc = matrix.tocsc()
    return lambda b: spla.spsolve(csc, b)


def _sparse_for(matrix: sp.csr_matrix, dtype: torch.dtype, device: torch.device):
    """``matrix`` for :class:`_SparseLinear`: scipy CSR of ``dtype`` on CPU, torch CSR elsewhere."""
    if device.type == "cpu":
        return matrix.astype(np.float32 if dtype == torch.float32 else np.float64)
    return _torch_csr(matrix, dtype, device)


def _torch_csr(matrix: sp.csr_matrix, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """A scipy CSR as a torch sparse CSR tensor (int32 indices when they fit)."""
    index_dtype = np.int32 if max(matrix.nnz, *matrix.shape) < 2**31 else np.int64
    with warnings.catch_warnings():  # "Sparse CSR tensor support is in beta state"
        warnings.simplefilter("ignore", UserWarning)
        return torch.sparse_csr_tensor(
            torch.as_tensor(matrix.indptr.astype(index_dtype), device=device),
            torch.as_tensor(matrix.indices.astype(index_dtype), device=device),
            torch.as_tensor(matrix.data, dtype=dtype, device=device),
            size=matrix.shape,
            check_invariants=False,
        )


def _check_jacobians(jacobians: torch.Tensor, num_faces: int) -> None:
    if jacobians.shape != (num_faces, 3, 3):
        raise ShapeError(f"jacobians must be (F, 3, 3) with F = {num_faces}, got {tuple(jacobians.shape)}")
