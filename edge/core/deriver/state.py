"""The state the derivation's parts share: what `SectionDeriver.__init__` sets, typed.

Each part of `edge.core.derivation.SectionDeriver` (edge/core/deriver/, docs/architecture.md
"The derivation's parts") derives from `DeriverState`, so that every attribute it reads
is declared once, here, with its type and unit; the values are set in
`SectionDeriver.__init__` and the parts' `_init_*` methods. `_SectionAccumulator` holds
the sums over one section's kept segments.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # types only: acquisition is imported when an anti-alias filter is given
    from edge.core.acquisition import AntiAliasFilter
    from edge.core.bands import BandGrid
    from edge.core.deriver.config import DerivationConfig
    from edge.core.deriver.record import Section
    from edge.core.inverse import Prewhitening, StreamingPrewhitener
    from edge.core.spectra import SegmentSpectra

# a segment waiting for inverse mode's batch: (g, first row, end row, kinematics, mean squares)
# with kinematics (v1, v_avg, v2 [m/s], t0, t1 [s, sample clock], u0, u1 [s, UTC])
Kinematics = tuple[float, float, float, float, float, float, float]
PendingSegment = tuple[int, int, int, Kinematics, np.ndarray]


class _SectionAccumulator:
    """Sums over the kept segments of one section (all channels)."""

    def __init__(self, index: int, n_channels: int, n_lines: int):
        self.index = index
        self.used = 0
        self.discarded: dict[str, int] = {}
        self.sum_r = np.zeros((n_channels, n_lines))
        self.sum_p = np.zeros((n_channels, n_lines))
        self.valid = np.ones(n_lines, dtype=bool)
        self.sum_ms = np.zeros(n_channels)
        self.sum_n = np.zeros((n_channels, n_lines))  # noise roughness PSD (when a noise model is known)
        self.noise_segments = 0
        self.noise_measured = False
        self.speeds: list[float] = []      # v1, v2 of segments with kinematics (<= 2K values)
        self.v_avgs: list[float] = []
        self.kept_v: list[float] = []      # v_avg of the kept segments (<= K values)
        self.sync_sum: np.ndarray | None = None   # wheel harmonics' tapered sums (C, harmonics), complex
        self.sync_u1 = 0.0                         # sum of the taper weights
        self.sync_resp: np.ndarray | None = None  # sum over the segments of the cells' response per line
        self.sync_u2 = 0.0                         # sum of the squared taper weights
        self.t0 = math.inf
        self.t1 = -math.inf
        self.u0 = math.inf
        self.u1 = -math.inf
        self.resolved = 0

    def discard(self, reason: str) -> None:
        self.discarded[reason] = self.discarded.get(reason, 0) + 1


class DeriverState:
    """The attributes of a SectionDeriver that its parts read and write (declarations only)."""

    # the run's parameters
    config: DerivationConfig
    fs: float                      # f_s [Hz]
    n_channels: int                # C
    anti_alias: AntiAliasFilter | None
    _l: float                      # l_s, the segment length [m]
    _step: float                   # the segment step l_s (1 - overlap) [m]
    _q: int                        # segment steps per section hop
    _k: int                        # K, segments per section
    _inverse: bool                 # inverse mode (else paper mode)
    _v_floor: float                # the lowest average speed of a kept segment [m/s]
    _cap_seg: int                  # samples of one segment at _v_floor
    # bands and lines
    bands_m: np.ndarray            # nominal band centre wavelengths [m]
    limit_db: np.ndarray           # ISO 3095 limit per band [dB re 1 um]
    _centres: np.ndarray           # exact band centres [cycle/m]
    _n_lines: int                  # lines kappa_j = j / l_s, j = 0 .. _n_lines - 1
    _first_line: int
    _band_grid: BandGrid
    _band_var: np.ndarray
    # the pre-whitening and the paper mode's segment spectra
    prewhitening: Prewhitening
    _spectra: SegmentSpectra
    _pw: StreamingPrewhitener
    # the noise (noise.py)
    _noise_psd: float | None       # the configured white N_a [(m/s^2)^2/Hz], or None
    _nw: int                       # standstill window [samples]
    _nw_buf: np.ndarray | None     # (C, _nw), None when the standstill is not measured
    _nw_fill: int
    _nw_count: int                 # standstill windows averaged so far
    _nw_pos: float                 # position of the open window [m]
    _nw_psd: np.ndarray            # (C, _nw // 2 + 1) measured N_a [(m/s^2)^2/Hz]
    _nw_win: np.ndarray
    _nw_scale: np.ndarray
    _nw_smooth: tuple[np.ndarray, np.ndarray]
    # inverse mode (inverse_mode.py)
    _nc: int                       # cells per segment
    _dx: float                     # cell width [m]
    _wheel_bins: int
    _wheel_harmonics: int
    _wheel_step_cells: int
    _wheel_dec: int
    _wheel_orders: np.ndarray
    _wheel_basis: np.ndarray
    _cell_window: np.ndarray
    _cell_scale: np.ndarray
    _cell_lines: int
    _kappa: np.ndarray             # kappa_j [cycle/m]
    _sinc2_cell: np.ndarray
    _f_top: float                  # [Hz]
    _cells_per_step: int | None
    _cell_cache: tuple[int, np.ndarray, np.ndarray] | None
    _stretch_cells: np.ndarray
    _pending: list[PendingSegment]
    # the buffers and the stream's cursors (buffers.py)
    _chunk: int
    _cap: int
    _pos: np.ndarray               # positions [m] per buffered sample
    _flags: np.ndarray
    _raw: np.ndarray               # (C, _cap) acceleration [m/s^2]
    _y: np.ndarray                 # (C, _cap) pre-whitened
    _utc: np.ndarray               # UTC [s], NaN where not fed
    _base: int
    _n: int
    _ny: int
    _in: int
    _hw: float                     # high-water position [m]
    _last_valid: np.ndarray | None
    _last_bad: int
    _gap_run: int
    _resettle: bool
    _gap_free: int
    _settle: int
    _g_next: int | None
    _acc: dict[int, _SectionAccumulator]
    _flushed: bool
    _st_a: np.ndarray
    _st_p: np.ndarray
    _st_v: np.ndarray
    _st_u: np.ndarray
    _st_has_u: bool
    _st_n: int

    if TYPE_CHECKING:  # the parts call each other through the deriver (declarations for the checker only)
        def _ingest(self, a: np.ndarray, p: np.ndarray, v: np.ndarray, u: np.ndarray | None) -> list[Section]: ...
        def _accumulate(self, g: int, p: np.ndarray, r: np.ndarray, valid: np.ndarray, noise: np.ndarray | None,
                        ms: np.ndarray, kin: Kinematics | None, sync: tuple | None = None) -> list[Section]: ...
        def _flush_pending(self) -> list[Section]: ...
        def _noise_available(self) -> bool: ...
        def _noise_at(self, f: np.ndarray) -> np.ndarray: ...
