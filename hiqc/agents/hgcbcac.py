"""HGCBCAC: HGCBC with a Gaussian low level over k-action chunks (decisions: HGCBCAC re-queries per chunk).

π_L(a_{i:i+k} | s_i, subgoal) is a std-1 diagonal Gaussian over k·|A| numbers, start rows satisfy
i + k <= e(i), and each query's k actions run open-loop before the high level is queried again. Reading A
(`hierarchy_reading: A`) is `hgcbc_raw.RawSubgoalHGCBC` with this k.
"""

from hiqc.agents.hgcbc import HGCBC


class HGCBCAC(HGCBC):
    """Config keys: `HGCBC`'s, and
    chunk_size: k <= subgoal_steps, the actions of one low-level query (`Hierarchical.chunk_len`).
    """

    name = "hgcbcac"
