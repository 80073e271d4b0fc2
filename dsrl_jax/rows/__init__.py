"""Constraint rows ``A u + b >= 0``: the one home of every row a shield enforces.

- ``cbf``: continuous-time CBF/HOCBF rows by autodiff (paper eqs. cbfeqt, minimaxcbf);
- ``sampled``: rows and margins of the zero-order-hold plant;
- ``robust``: rows tightened to their worst case over the ambiguity ball.
"""

from dsrl_jax.rows.cbf import continuous_rows, first_order_terms, split_kappa
from dsrl_jax.rows.robust import robust_rows
from dsrl_jax.rows.rows import constraint_rows, unmargined_rows
from dsrl_jax.rows.sampled import margin, register, sampled_barrier, sampled_rows

__all__ = ["constraint_rows", "continuous_rows", "first_order_terms", "margin", "register",
           "robust_rows", "sampled_barrier", "sampled_rows", "split_kappa", "unmargined_rows"]
