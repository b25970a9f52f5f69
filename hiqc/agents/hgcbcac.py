"""HGCBCAC: HGCBC with a Gaussian low level over k-action chunks (decisions: HGCBCAC re-queries per chunk).

π_L(a_{i:i+k} | s_i, subgoal) is a std-1 diagonal Gaussian over k·|A| numbers, start rows satisfy
i + k <= e(i), and each query's k actions run open-loop before the high level is queried again. Reading A
(`hierarchy_reading: A`) is `hgcbc_raw.RawSubgoalHGCBC` with this k.
"""

from hiqc.agents.hgcbc import HGCBC
from hiqc.config_keys import COUNT, AtMost, Key, keys_of

KEYS = (
    *keys_of("hgcbc"),
    Key("chunk_size", 5, COUNT, "k: the actions of one low-level query"),
    AtMost("chunk_size", "subgoal_steps", "a chunk must not run past the subgoal it heads for"),
)


class HGCBCAC(HGCBC):
    name = "hgcbcac"
