"""QPS (section 4.6): only the almost-active safety rows enter the QP, carried from replan to
replan; the back-offs of rows the true SI found violated."""

from __future__ import annotations

import numpy as np

from planner.optimization.linearization import LinearizedQP
from planner.optimization.problem import PAD_RHS
from planner.optimization.safety_rows import _normalised_rows


class QPSSelection(LinearizedQP):
    """The rows written into the QP: all of them (QP) or the selected ones (QPS), with their
    back-offs; the QPS block grows when a selection outgrows it."""

    def _fill_safety(
        self, c: np.ndarray, grad: np.ndarray, bound: np.ndarray, z_lin: np.ndarray
    ) -> int:
        """Write the selected rows into G, h; returns the number of real (non-padding) rows.

        Row (k, r) reads m_krᵀ z_(k) ≤ bound − b_kr − c_kr + m_krᵀ z_k^0: (4.20) with a back-off
        b_kr ≥ 0 that is zero until the true SI of a solution exceeded S_a in that row.
        """
        N = self.config.N
        if self.config.formulation == "qp":
            grad, rhs, relaxable = _normalised_rows(
                grad, bound - self._margin - c + np.einsum("krc,kc->kr", grad, z_lin),
                self._relaxable(N) + self._margin,
            )  # fmt: skip
            self.qp.set_safety_rows(grad, rhs, relaxable)
            return N * self.n_rows
        P = self.n_pairs
        counts = [len(rows) for rows in self._selected]
        ks = np.repeat(np.arange(N), counts)
        rs = np.concatenate(self._selected).astype(int) if ks.size else np.zeros(0, int)
        if self._hard_steps() < N:
            ks, rs = self._capped_tail(ks, rs, bound - self._margin - c)
        order = np.lexsort((rs, ks))  # by step, then row: distance rows before momentum rows
        ks, rs = ks[order], rs[order]
        momentum = rs >= P
        need = tuple(int(np.bincount(ks[momentum == m], minlength=1).max()) for m in (0, 1))
        cap = list(self._capacity)
        if need[0] > cap[0] or need[1] > cap[1]:  # grow once (one new canonicalisation)
            for i in (0, 1):
                while cap[i] < need[i]:
                    cap[i] = min(P, 2 * cap[i])
            self._capacity = (cap[0], cap[1])
            self.qp = self._build(*self._capacity)
            # the soft twin is only solved by the evasive fallback, which builds it at the new
            # capacity when it needs it (Fallback._evade): a rebuild here would canonicalise a
            # second problem inside this replan for a fallback that rarely comes
            self._soft = None
            self.rebuilds += 1
        # only the selected rows: (4.20) with the back-off, normalised (as for the full QP)
        g_sel = grad[ks, rs]
        g_sel, rhs_sel, relax_sel = _normalised_rows(
            g_sel,
            bound[ks, rs] - self._margin[ks, rs] - c[ks, rs]
            + np.einsum("mc,mc->m", g_sel, z_lin[ks]),
            self._relaxable(N)[ks, rs] + self._margin[ks, rs],
        )  # fmt: skip
        # slot of each row in its step's block: distance rows from 0, momentum rows from cap[0]
        group = 2 * ks + momentum
        first = np.searchsorted(group, group)  # group is non-decreasing
        slots = np.arange(len(ks)) - first + np.where(momentum, cap[0], 0)
        G = np.zeros((N, cap[0] + cap[1], grad.shape[-1]))
        h = np.full((N, cap[0] + cap[1]), PAD_RHS)
        b = np.zeros((N, cap[0] + cap[1]))
        G[ks, slots], h[ks, slots], b[ks, slots] = g_sel, rhs_sel, relax_sel
        self.qp.set_safety_rows(G, h, b)
        return len(ks)

    def _capped_tail(
        self, ks: np.ndarray, rs: np.ndarray, slack: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """The selected rows (step ks, row rs) with each step of the soft tail (k ≥ hard_steps:
        guidance only, docs/scaling.md) cut to the block's capacity of each kind, keeping the
        rows of least ``slack`` (N, R) at z_lin, so that the tail never grows the block."""
        momentum = rs >= self.n_pairs
        group = 2 * ks + momentum
        by = np.lexsort((slack[ks, rs], group))
        rank = np.arange(len(by)) - np.searchsorted(group[by], group[by])
        limit = np.where(momentum[by], self._capacity[1], self._capacity[0])
        kept = by[(ks[by] < self._hard_steps()) | (rank < limit)]
        return ks[kept], rs[kept]

    def _shift_selection(self) -> None:
        """Move the almost-active rows T_c steps earlier; new tail steps inherit the last one."""
        Tc, N = self.config.Tc, self.config.N
        sel = self._selected[Tc:] or [np.zeros(0, int)]
        self._selected = sel + [sel[-1]] * (N - len(sel))

    def _shift_margin(self) -> None:
        """Carry the back-offs T_c steps earlier (the tail inherits the last step), halved."""
        Tc = self.config.Tc
        keep = self._margin[Tc:] if Tc < len(self._margin) else self._margin[-1:]
        tail = np.repeat(keep[-1:], len(self._margin) - len(keep), 0)
        self._margin = 0.5 * np.concatenate([keep, tail])

    def _selected_agents(self) -> np.ndarray:
        """The agent ellipsoids with a row in the QPS selection (sorted indices)."""
        rows = np.concatenate(self._selected).astype(int)
        return np.unique(rows % self.n_pairs % self.n_agents)

    def _selection_mask(self) -> np.ndarray:
        """(N, R) True for the rows now selected into the QPS block."""
        mask = np.zeros((self.config.N, self.n_rows), dtype=bool)
        steps = np.repeat(np.arange(self.config.N), [len(sel) for sel in self._selected])
        mask[steps, np.concatenate(self._selected).astype(int)] = True
        return mask

    def _select_from(self, g: np.ndarray, *, union: bool = False) -> None:
        """Section 4.6: keep rows whose slack S_a − g is at most the threshold.

        With ``union`` the rows already selected stay (verification passes only ever add rows).
        """
        slack = self.config.safety.S_a - g
        new = [np.flatnonzero(s <= self.config.qps_threshold) for s in slack]
        if union:
            new = [np.union1d(a, b) for a, b in zip(self._selected, new, strict=True)]
        self._selected = new
