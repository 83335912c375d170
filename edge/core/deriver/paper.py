"""Paper mode: segment spectra with each segment's average speed (the method as published).

The segment periodograms themselves are edge.core.spectra.SegmentSpectra; what is the
paper mode's own here is the noise roughness PSD of a segment (docs/derivation.md).
`PaperMode` is a part of `edge.core.derivation.SectionDeriver` (docs/architecture.md
"The derivation's parts").
"""

from __future__ import annotations

import numpy as np

from edge.core.receptance import transfer_magnitude_sq
from edge.core.deriver.state import DeriverState


class PaperMode(DeriverState):
    """SectionDeriver's paper-mode part."""

    def _paper_noise(self, nseg: int, valid: np.ndarray) -> np.ndarray:
        """Noise roughness PSD of a paper-mode segment: v N_a / |H(kappa v)|^2 (v = l_s f_s / N)."""
        v = self._l * self.fs / nseg
        out = np.zeros((self.n_channels, self._n_lines))
        k = np.nonzero(valid)[0]
        if k.size:
            f = k * v / self._l
            h2 = transfer_magnitude_sq(f, self.config.vehicle_track, self.config.axle_spacing_m or 0.0)
            out[:, k] = v * self._noise_at(f) / h2
        return out
