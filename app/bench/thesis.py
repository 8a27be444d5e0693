"""The dissertation's figures of Tables 5.2 and 5.4 (Tsai 2014), hard-coded from the text."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class ThesisRow:
    """One column of Table 5.2 / 5.4 of the dissertation (Tsai 2014), as published.

    Attributes:
        variables, equalities: "# of variables" / "# of equality constraints" (one merged cell
            per table, the same figure for NLP, QP and QPS).
        inequalities: "# of inequality constraints" ("10~28": varied over iterations, QPS).
        iterations: "# of iterations" (control steps to reach the goal).
        mean_s: "Average solving time (sec)" per iteration.
        taylor_s: "Average time of Taylor series expansion (sec)" (numerical gradients);
            ``None`` where the table has "-" (NLP).
    """

    variables: int
    equalities: int
    inequalities: str
    iterations: int
    mean_s: float
    taylor_s: float | None


def _thesis_table(
    variables: int, equalities: int, cols: dict[str, tuple[str, int, float, float | None]]
) -> dict[str, ThesisRow]:
    return {f: ThesisRow(variables, equalities, *vals) for f, vals in cols.items()}


# The DISSERTATION's published numbers (Tables 5.2 and 5.4, dissertation.txt lines ~1054/1128):
# (inequalities, iterations, average solving time s, average Taylor expansion time s).
DISSERTATION: dict[str, dict[str, ThesisRow]] = {
    "two_link_hrc": _thesis_table(
        96,
        64,
        {
            "nlp": ("16", 334, 6.2853, None),
            "qp": ("512", 337, 0.0096, 0.0036),
            "qps": ("10~28", 334, 0.0069, 0.0013),
        },
    ),
    "two_link_rrc": _thesis_table(
        96,
        64,
        {
            "nlp": ("16", 238, 5.2604, None),
            "qp": ("128", 236, 0.0082, 0.0010),
            "qps": ("20~26", 236, 0.0080, 0.0011),
        },
    ),
    "itri_hrc": _thesis_table(
        252,
        168,
        {
            "nlp": ("12", 258, 44.9334, None),
            "qp": ("1440", 228, 0.0938, 0.0718),
            "qps": ("0~58", 219, 0.0298, 0.0209),
        },
    ),
    "itri_rrc": _thesis_table(
        252,
        168,
        {
            "nlp": ("12", 360, 19.912, None),
            "qp": ("216", 306, 0.0318, 0.0171),
            "qps": ("10~60", 306, 0.0282, 0.0125),
        },
    ),
}
