"""The SPEC's stable name of the LGCP belief (SPEC section 6): ``from hbrl.belief import LGCPBelief``.

The belief lives in `hbrl.model.belief`; this module re-exports its public names so that code
written against the SPEC keeps working.
"""

from hbrl.model.belief import (
    STATE_KEYS,
    U_BOUND,
    BeliefParams,
    LGCPBelief,
    NumpyBelief,
    precision_matrix,
)

__all__ = ["STATE_KEYS", "U_BOUND", "BeliefParams", "LGCPBelief", "NumpyBelief", "precision_matrix"]
