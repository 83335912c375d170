"""What the derivation's parts share: the boundary tolerance and the per-sample flags.

Part of the derivation (edge.core.derivation, docs/architecture.md).
"""

_EPS_M = 1e-9          # positions within 1 nm of a segment boundary count as on it
_F_MISSING, _F_GPS, _F_REVERSE, _F_SETTLE = 1, 2, 4, 8
