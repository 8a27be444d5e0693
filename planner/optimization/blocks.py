"""Building blocks of the QP (4.37): the discrete model (4.7)–(4.9), first differences, the
banded running sums, the soft tail of a long horizon and the shifted warm start's index."""

from __future__ import annotations

from typing import Literal

import cvxpy as cp
import numpy as np
import scipy.sparse as sp

Order = Literal["C", "F"]  # how a block of steps × entries is flattened

# Soft tail of a long horizon (QPProblem(hard_steps=K) with K < N): every safety row of a step
# k ≥ K may be violated by that step's τ_k ≥ 0 at the L1 price TAIL_PENALTY·τ_k (rows normalised:
# τ ≈ rad). The price is that of the look-ahead rows: large against the objective, so an
# optimum keeps the tail whenever the hard steps allow it (an exact penalty), but a prediction
# that makes the far end infeasible no longer makes the whole QP infeasible (docs/scaling.md).
TAIL_PENALTY = 1e3


def _difference_gram(N: int, n: int) -> sp.csc_matrix:
    """DᵀD for the first differences of N stacked n-vectors with w_(−1) = 0: vec(w)ᵀ DᵀD vec(w)
    = ‖w_(0)‖² + Σ_(k≥1) ‖w_(k) − w_(k−1)‖² (row-major vec)."""
    D = sp.eye(N * n, format="csr") - sp.eye(N * n, k=-n, format="csr")
    return sp.csc_matrix(D.T @ D)


def discrete_model(n: int, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """A_d and B_d of the discretised double integrator (4.7)–(4.9)."""
    eye = np.eye(n)
    A = np.block([[eye, dt * eye], [np.zeros((n, n)), eye]])
    B = np.vstack([0.5 * dt**2 * eye, dt * eye])
    return A, B


def _soft_tail(
    g_z: cp.Expression, N: int, capacity: int, hard_steps: int
) -> tuple[cp.Expression, cp.Variable]:
    """g_z − τ on every row of the steps k ≥ hard_steps (one τ_k per step, shared by its rows):
    the soft tail of :class:`QPProblem`. The solver's variable is τ_cost = TAIL_PENALTY·τ at unit
    price (as for ρ and σ_T), entered through one constant sparse matrix (one entry per row)."""
    tail = N - hard_steps
    tail_cost = cp.Variable(tail, name="tail_cost")
    rows = np.arange(hard_steps * capacity, N * capacity)
    cols = np.repeat(np.arange(tail), capacity)
    E = sp.csc_matrix(
        (np.full(len(rows), 1.0 / TAIL_PENALTY), (rows, cols)), shape=(N * capacity, tail)
    )
    return g_z - E @ tail_cost, tail_cost


def _running_sum(
    a: cp.Expression,
    B: cp.Expression,
    z: cp.Variable,
    n: int,
    dt: float,
    band: list[tuple[cp.Constraint, cp.Constraint, cp.Variable]],
) -> cp.Expression:
    """a + Δt Σ_(k=1)^(N−1) B_k q̇_(k) (B = [B_1, …, B_(N−1)], (m, (N−1) n)) as the last entry
    of a running sum S_(k) = S_(k−1) + Δt B_k q̇_(k), S_(0) = a: a variable S (N−1, m) and
    equality rows that each touch one step. Appends (first row, other rows, S) to ``band``."""
    N = z.shape[0]
    m = a.shape[0]
    S = cp.Variable((N - 1, m), name="running_sum")
    terms = cp.vstack([B[:, k * n : (k + 1) * n] @ z[k, n:] for k in range(N - 1)])
    first = S[0] == a + dt * terms[0]
    rest = S[1:] == S[:-1] + dt * terms[1:]
    band.append((first, rest, S))
    return S[N - 2]


def _shift_block(steps: int, inner: int, order: Order, shift: int) -> np.ndarray:
    """For a block of ``steps`` × ``inner`` entries flattened in ``order`` ("C": step-major,
    "F": column-major), the old position of each new entry when step k takes the old step
    min(k + shift, steps − 1)."""
    k = np.minimum(np.arange(steps) + shift, steps - 1)
    old = np.arange(steps * inner).reshape((steps, inner), order=order)  # old[k, j]: position
    return old[k].reshape(-1, order=order)
