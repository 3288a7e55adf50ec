"""The one range check every layer's config uses (``ValueError`` naming the field).

A config is checked once, at construction, before anything is traced: a value
of the wrong kind (a string, a bool, None), NaN or infinity, a fraction where
a count is wanted, or a number out of range stops with a message that names
``Owner.field``, the value and the allowed range.
"""

from __future__ import annotations

import math
import numbers


def check_number(owner: str, name: str, value, lo, hi, *, integer: bool = False,
                 lo_open: bool = False, hi_open: bool = False) -> None:
    """Raise ``ValueError`` unless ``value`` is a finite number in range.

    Args:
      owner, name: how the message names the field (``owner.name``).
      value: the value to check (Python or NumPy scalars; bools are refused).
      lo, hi: the range, ``[lo, hi]``; ``lo_open`` and ``hi_open`` leave an
        end out.
      integer: the value must be an integer type (a count, a size, a seed).
    """
    kind = "an int" if integer else "a number"
    typed = isinstance(value, numbers.Integral if integer else numbers.Real)
    if isinstance(value, bool) or not typed or not math.isfinite(value):
        raise ValueError(f"{owner}.{name} must be {kind}, got {value!r}")
    above = value > lo if lo_open else value >= lo
    below = value < hi if hi_open else value <= hi
    if not (above and below):
        left, right = "(" if lo_open else "[", ")" if hi_open else "]"
        raise ValueError(f"{owner}.{name} = {value!r} is out of range {left}{lo}, {hi}{right}")


def all_finite(tree) -> bool:
    """Whether every floating-point leaf of the pytree ``tree`` is finite (no NaN, no inf).

    Checked on the host with NumPy: an eager ``jnp.all(jnp.isfinite(leaf))``
    compiles two XLA programs for every new leaf shape (about 50 ms each on
    the 2-core machine: 50 compiles and 2.6 s for the tiny agent's parameters
    in tests/agents/test_train.py).
    """
    import jax
    import jax.numpy as jnp
    import numpy as np

    leaves = (np.asarray(x) for x in jax.tree.leaves(tree))
    return all(bool(np.isfinite(a).all()) for a in leaves
               if jnp.issubdtype(a.dtype, jnp.inexact))  # bfloat16 included
