"""Structure-learning baselines of the FOCUS paper (Table 1): LNCM (Ke et al. 2019).

Needs torch (the `rl` extra); `import focus_rs` does not import this package.
"""

from focus_rs.baselines.lncm import LNCMConfig, LNCMResult, learn_structure_lncm

__all__ = ["LNCMConfig", "LNCMResult", "learn_structure_lncm"]
