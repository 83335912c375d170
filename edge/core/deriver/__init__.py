"""The parts of the derivation (edge.core.derivation; docs/architecture.md "The derivation's parts").

`record` (the `Section` record), `assembly` (segments into sections), `noise` (the noise
model and the standstill estimate), `paper` and `inverse_mode` (the two modes),
`buffers` (the staging chunk and the sample buffer), `grid` (what they share).
Users import from edge.core.derivation (or the old name edge.derivation), not from here.
"""
