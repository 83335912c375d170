"""Random rail (and wheel) roughness profiles with a prescribed one-third-octave spectrum.

The random part is a sum of sinusoids on the Fourier lines kappa_j = j / L of the
profile length L (a periodic synthesis by inverse FFT) with deterministic
amplitudes and random phases from the seed, so that the full-length periodogram
of the untapered random part reproduces the envelope's band mean squares: line
j of one-sided PSD P_j [m^2/(cycle/m)] has amplitude sqrt(2 P_j dkappa), and the
P_j are set (iteratively, a few passes) so that the EN 15610 Annex C band sums
(``edge.bands.band_mean_squares``) equal (1e-6 m)^2 10^(L_b/10) in every band
between lambda_min and lambda_max (no energy outside them). Corrugation components
A sin(2 pi x / lambda_c + phi) are added, then the total is tapered by half-cosines
over the first and last ``taper_m``.

Envelope: ``"iso3095"`` is the ISO 3095:2013 limit (``edge.bands.iso3095_limit_db``)
continued from 40 cm to 1 m by ``extension`` ("slope" continues the 40-20 cm slope,
"flat" holds 17.1 dB); or a table of (wavelength_m, level_db) rows, interpolated
linearly in level against lg(wavelength) between rows (never extrapolated).
``offset_db`` shifts the whole envelope.

A wheel roughness (optional) is synthesised the same way on the lines j / C of the
wheel circumference C, so it repeats every revolution; the contact sees rail +
wheel roughness.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.interpolate import CubicSpline

from edge.core import bands


def _check_positive(name: str, value, allow_zero: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name} must be a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value) or value < 0 or (value == 0 and not allow_zero):
        raise ValueError(f"{name} must be finite and {'>= 0' if allow_zero else '> 0'}, got {value!r}")
    return value


def _corrugation_tuple(c, i: int) -> tuple[float, float, float | None]:
    """(wavelength_m, amplitude_m, phase_rad or None) from a tuple or an object with those attributes."""
    if hasattr(c, "wavelength_m"):
        lam, amp, phase = c.wavelength_m, c.amplitude_m, getattr(c, "phase_rad", None)
    else:
        try:
            items = tuple(c)
        except TypeError:
            raise ValueError(f"corrugations[{i}] must be (wavelength_m, amplitude_m[, phase_rad]), got {c!r}") from None
        if len(items) not in (2, 3):
            raise ValueError(f"corrugations[{i}] must be (wavelength_m, amplitude_m[, phase_rad]), got {c!r}")
        lam, amp = items[0], items[1]
        phase = items[2] if len(items) == 3 else None
    lam = _check_positive(f"corrugations[{i}].wavelength_m", lam)
    amp = _check_positive(f"corrugations[{i}].amplitude_m", amp, allow_zero=True)
    if phase is not None:
        phase = float(phase)
        if not math.isfinite(phase):
            raise ValueError(f"corrugations[{i}].phase_rad must be finite, got {phase!r}")
    return lam, amp, phase


@dataclass(frozen=True)
class WheelRoughnessSpec:
    """Wheel roughness, periodic with the wheel's circumference.

    Attributes:
        circumference_m: rolling circumference C [m] (default: 0.92 m diameter).
        lambda_min_m, lambda_max_m: band range [m] (lambda_max <= C).
        envelope, extension, offset_db: as in :class:`RoughnessSpec` (default the
            ISO 3095 limit minus 5 dB).
        corrugations: periodic components (wavelength_m, amplitude_m[, phase_rad]);
            a wavelength is rounded to the nearest C / n so the wheel stays periodic.
    """

    circumference_m: float = math.pi * 0.92
    lambda_min_m: float = 0.02
    lambda_max_m: float = 0.8
    envelope: object = "iso3095"
    extension: str = "slope"
    offset_db: float = -5.0
    corrugations: tuple = ()

    def __post_init__(self) -> None:
        c = _check_positive("wheel.circumference_m", self.circumference_m)
        _validate_band_range("wheel.", self.lambda_min_m, self.lambda_max_m, c)
        _validate_envelope("wheel.", self.envelope, self.extension, self.offset_db)
        for i, comp in enumerate(self.corrugations):
            _corrugation_tuple(comp, i)


def _validate_band_range(prefix: str, lam_min, lam_max, length) -> None:
    lam_min = _check_positive(prefix + "lambda_min_m", lam_min)
    lam_max = _check_positive(prefix + "lambda_max_m", lam_max)
    if lam_min > lam_max:
        raise ValueError(f"{prefix}lambda_min_m ({lam_min}) must not exceed {prefix}lambda_max_m ({lam_max})")
    if lam_max > length:
        raise ValueError(f"{prefix}lambda_max_m ({lam_max}) must not exceed the length ({length} m)")
    for name, v in (("lambda_min_m", lam_min), ("lambda_max_m", lam_max)):
        try:
            bands.band_index(v)
        except ValueError:
            raise ValueError(f"{prefix}{name} ({v}) must be a one-third-octave band centre (R10: 0.02, 0.025, "
                             "0.0315, ..., 0.8, 1.0)") from None


def _validate_envelope(prefix: str, envelope, extension, offset_db) -> None:
    if extension not in bands.EXTENSIONS:
        raise ValueError(f"{prefix}extension must be one of {bands.EXTENSIONS}, got {extension!r}")
    if isinstance(offset_db, bool) or not isinstance(offset_db, (int, float)) or not math.isfinite(offset_db):
        raise ValueError(f"{prefix}offset_db must be a finite number, got {offset_db!r}")
    if isinstance(envelope, str):
        if envelope != "iso3095":
            raise ValueError(f"{prefix}envelope must be 'iso3095' or a table of (wavelength_m, level_db), got {envelope!r}")
        return
    try:
        table = np.asarray(envelope, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{prefix}envelope table must be rows of (wavelength_m, level_db)") from None
    if table.ndim != 2 or table.shape[1] != 2 or table.shape[0] < 1:
        raise ValueError(f"{prefix}envelope table must be rows of (wavelength_m, level_db), got shape {table.shape}")
    if not np.all(np.isfinite(table)) or np.any(table[:, 0] <= 0):
        raise ValueError(f"{prefix}envelope table: wavelengths must be > 0 and levels finite")
    if len(np.unique(table[:, 0])) != len(table):
        raise ValueError(f"{prefix}envelope table: a wavelength appears twice")


def envelope_levels_db(envelope, wavelengths_m, extension: str = "slope", offset_db: float = 0.0) -> np.ndarray:
    """Envelope level [dB re 1 um] at nominal band centre wavelengths.

    ``envelope`` is "iso3095" (the limit via ``edge.bands.iso3095_limit_db``) or a
    table of (wavelength_m, level_db) rows, interpolated linearly against
    lg(wavelength); a band outside the table's span raises ValueError.
    """
    lam = np.asarray(wavelengths_m, dtype=float)
    _validate_envelope("", envelope, extension, offset_db)
    if isinstance(envelope, str):
        levels = np.atleast_1d(bands.iso3095_limit_db(lam, extension=extension)).astype(float)
        if np.any(np.isnan(levels)):
            raise ValueError("the ISO 3095 envelope covers 3.15 mm .. 1 m only")
    else:
        table = np.asarray(envelope, dtype=float)
        order = np.argsort(table[:, 0])
        lw, lv = np.log10(table[order, 0]), table[order, 1]
        x = np.log10(np.atleast_1d(lam))
        tol = 1e-9
        if np.any(x < lw[0] - 0.01) or np.any(x > lw[-1] + 0.01):  # 0.01 in lg = 2 %: nominal vs exact centres
            raise ValueError(f"envelope table spans {10 ** lw[0]:.4g}..{10 ** lw[-1]:.4g} m; it does not cover "
                             f"{np.min(lam):.4g}..{np.max(lam):.4g} m")
        levels = np.interp(np.clip(x, lw[0] - tol, lw[-1] + tol), lw, lv)
    return levels + offset_db


@dataclass(frozen=True)
class RoughnessSpec:
    """What to synthesise (all lengths in m).

    Attributes:
        length_m: profile length L (30.5 m, the paper's).
        lambda_min_m, lambda_max_m: band centres of the shortest and longest band
            (0.02 .. 1 m); no random energy outside those bands' edges.
        envelope: "iso3095" or rows of (wavelength_m, level_db).
        extension: continuation of ISO 3095 above 40 cm: "slope" (default) or "flat".
        offset_db: added to the envelope.
        corrugations: components (wavelength_m, peak amplitude_m[, phase_rad]) or
            objects with those attributes; phase None/absent: random from the seed.
        taper_m: half-cosine taper length at each end (0: none).
        spacing_m: target grid spacing (the grid is L / N with N = ceil(L / spacing)).
        wheel: optional :class:`WheelRoughnessSpec`.
    """

    length_m: float = 30.5
    lambda_min_m: float = 0.02
    lambda_max_m: float = 1.0
    envelope: object = "iso3095"
    extension: str = "slope"
    offset_db: float = 0.0
    corrugations: tuple = ((0.1, 50e-6),)
    taper_m: float = 0.5
    spacing_m: float = 0.0005
    wheel: WheelRoughnessSpec | None = None

    def __post_init__(self) -> None:
        length = _check_positive("length_m", self.length_m)
        _validate_band_range("", self.lambda_min_m, self.lambda_max_m, length)
        _validate_envelope("", self.envelope, self.extension, self.offset_db)
        taper = _check_positive("taper_m", self.taper_m, allow_zero=True)
        if 2 * taper >= length:
            raise ValueError(f"taper_m ({taper}) leaves nothing of length_m ({length})")
        dx = _check_positive("spacing_m", self.spacing_m)
        if dx > self.lambda_min_m / 8:
            raise ValueError(f"spacing_m ({dx}) must be <= lambda_min_m / 8 ({self.lambda_min_m / 8}) "
                             "so that the profile is resolved")
        for i, c in enumerate(self.corrugations):
            lam, _, _ = _corrugation_tuple(c, i)
            if lam > length:
                raise ValueError(f"corrugations[{i}].wavelength_m ({lam}) exceeds length_m ({length})")
            if lam < 2 * dx:
                raise ValueError(f"corrugations[{i}].wavelength_m ({lam}) is below 2 x spacing_m")
        if self.wheel is not None and not isinstance(self.wheel, WheelRoughnessSpec):
            raise ValueError("wheel must be a WheelRoughnessSpec or None")

    def target_levels_db(self) -> tuple[np.ndarray, np.ndarray]:
        """(nominal band wavelengths longest first, envelope levels dB re 1 um) of the random part."""
        lam = bands.nominal_wavelengths_m(self.lambda_min_m, self.lambda_max_m)
        return lam, envelope_levels_db(self.envelope, lam, self.extension, self.offset_db)


def _random_part(length_m: float, n: int, lam_min: float, lam_max: float, levels_db: np.ndarray,
                 rng: np.random.Generator) -> np.ndarray:
    """Periodic random profile on n points over length_m with band mean squares 1e-12 10^(L/10)."""
    dk = 1.0 / length_m
    centres = bands.exact_centres_cpm(bands.nominal_wavelengths_m(lam_min, lam_max))
    target = 1e-12 * 10.0 ** (np.asarray(levels_db) / 10.0)
    n_lines = n // 2 + 1
    lo, hi = bands.band_edges(centres)
    j_max = min(n_lines - 1, int(math.ceil(hi.max() / dk)) + 1)
    if j_max >= n_lines - 1:
        raise ValueError("spacing too coarse: the band range reaches the grid's Nyquist wavenumber")
    w = bands.band_weights(j_max + 1, dk, centres)  # (bands, lines)
    width = hi - lo
    # start from each line's width-weighted band density, then rescale per band
    # until the Annex C band sums hit the target (edge lines shared by two bands).
    density = target / width
    psd = (density @ w) / dk
    for _ in range(30):
        got = w @ psd
        ratio = np.where(got > 0, target / np.where(got > 0, got, 1.0), 1.0)
        cover = w.sum(axis=0)
        scale = np.where(cover > 0, (ratio @ w) / np.where(cover > 0, cover, 1.0), 0.0)
        psd = psd * scale
        if np.max(np.abs(ratio - 1)) < 1e-6:
            break
    amp = np.sqrt(2.0 * psd * dk)
    amp[0] = 0.0
    phase = rng.uniform(0.0, 2 * np.pi, size=amp.shape)
    spec = np.zeros(n_lines, dtype=complex)
    # x(n) = sum_j amp_j cos(2 pi j n / N + phi_j)  <=>  X_j = N amp_j e^{i phi_j} / 2 (irfft convention)
    spec[: j_max + 1] = 0.5 * n * amp * np.exp(1j * phase)
    return np.fft.irfft(spec, n)


def _taper(x_m: np.ndarray, length_m: float, taper_m: float) -> np.ndarray:
    """Raised-cosine taper (dimensionless, 0..1) over `taper_m` [m] at both ends of [0, length_m]:
    w = ¼ (1 − cos π r)(1 − cos π f), r = clip(x / taper, 0, 1), f = clip((L − x) / taper, 0, 1)."""
    if taper_m == 0:
        return np.ones_like(x_m)
    rise = np.clip(x_m / taper_m, 0.0, 1.0)
    fall = np.clip((length_m - x_m) / taper_m, 0.0, 1.0)
    return 0.25 * (1 - np.cos(np.pi * rise)) * (1 - np.cos(np.pi * fall))


@dataclass(frozen=True, eq=False)
class Profile:
    """A roughness profile on a uniform grid.

    Attributes:
        distance_m: grid 0, dx, ..., L [m] (both ends included; roughness 0 there when tapered).
        roughness_m: rail roughness on the grid [m], up positive.
        spec, seed: what it was made from.
        wheel_distance_m, wheel_roughness_m: one revolution of wheel roughness (or None).
    """

    distance_m: np.ndarray
    roughness_m: np.ndarray
    spec: RoughnessSpec
    seed: int | None
    wheel_distance_m: np.ndarray | None = None
    wheel_roughness_m: np.ndarray | None = None
    _rail: CubicSpline = field(init=False, repr=False)
    _wheel: CubicSpline | None = field(init=False, repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "_rail", CubicSpline(self.distance_m, self.roughness_m))
        wheel = None
        if self.wheel_roughness_m is not None:
            wheel = CubicSpline(self.wheel_distance_m, self.wheel_roughness_m, bc_type="periodic")
        object.__setattr__(self, "_wheel", wheel)

    @property
    def length_m(self) -> float:
        return float(self.distance_m[-1])

    @property
    def spacing_m(self) -> float:
        return float(self.distance_m[1] - self.distance_m[0])

    def _check_x(self, x_m) -> np.ndarray:
        x = np.asarray(x_m, dtype=float)
        if not np.all(np.isfinite(x)) or np.any(x < -1e-9) or np.any(x > self.length_m + 1e-9):
            raise ValueError(f"x_m must lie within 0..{self.length_m} m")
        return x

    def at(self, x_m) -> np.ndarray:
        """Rail roughness [m] at positions x_m (cubic-spline interpolation of the grid)."""
        return self._rail(self._check_x(x_m))

    def wheel_at(self, x_m) -> np.ndarray:
        """Wheel roughness [m] met at rolled distance x_m (periodic; zeros without a wheel spec)."""
        x = self._check_x(x_m)
        if self._wheel is None:
            return np.zeros(x.shape)
        assert self.wheel_distance_m is not None  # the spline _wheel is built from it
        c = float(self.wheel_distance_m[-1])
        return self._wheel(np.mod(x, c))

    def contact_at(self, x_m) -> np.ndarray:
        """Roughness at the contact [m]: rail + wheel, the wheel part tapered like the rail."""
        x = self._check_x(x_m)
        rail = self._rail(x)
        if self._wheel is None:
            return rail
        return rail + self.wheel_at(x) * _taper(x, self.length_m, self.spec.taper_m)


def generate_profile(spec: RoughnessSpec = RoughnessSpec(), seed: int | None = 0) -> Profile:
    """Synthesise a roughness profile.

    Parameters
    ----------
    spec : RoughnessSpec
    seed : int or None
        Seed of ``numpy.random.default_rng``; the same seed gives the same profile
        (the random part's phases are drawn first, then random corrugation phases,
        then the wheel's). None: fresh entropy.

    Returns
    -------
    Profile
        Random part (band mean squares of the envelope over the full untapered
        length) + corrugations, tapered; on N + 1 points 0..L, N = ceil(L / spacing_m).
    """
    if not isinstance(spec, RoughnessSpec):
        raise ValueError("spec must be a RoughnessSpec")
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0):
        raise ValueError(f"seed must be a non-negative integer or None, got {seed!r}")
    rng = np.random.default_rng(seed)
    length = float(spec.length_m)
    n = int(math.ceil(length / spec.spacing_m - 1e-9))
    x = np.arange(n + 1) * (length / n)
    lam, levels = spec.target_levels_db()
    rand = _random_part(length, n, spec.lambda_min_m, spec.lambda_max_m, levels, rng)
    r = np.concatenate([rand, rand[:1]])  # periodic: the point at L repeats 0
    for i, c in enumerate(spec.corrugations):
        wl, amp, phase = _corrugation_tuple(c, i)
        if phase is None:
            phase = float(rng.uniform(0.0, 2 * np.pi))
        r = r + amp * np.sin(2 * np.pi * x / wl + phase)
    r = r * _taper(x, length, spec.taper_m)
    wheel_x = wheel_r = None
    if spec.wheel is not None:
        w = spec.wheel
        circ = float(w.circumference_m)
        nw = int(math.ceil(circ / spec.spacing_m - 1e-9))
        wheel_x = np.arange(nw + 1) * (circ / nw)
        wlam = bands.nominal_wavelengths_m(w.lambda_min_m, w.lambda_max_m)
        wlev = envelope_levels_db(w.envelope, wlam, w.extension, w.offset_db)
        wr = _random_part(circ, nw, w.lambda_min_m, w.lambda_max_m, wlev, rng)
        wr = np.concatenate([wr, wr[:1]])
        for i, c in enumerate(w.corrugations):
            wl, amp, phase = _corrugation_tuple(c, i)
            wl = circ / max(1, round(circ / wl))
            if phase is None:
                phase = float(rng.uniform(0.0, 2 * np.pi))
            wr = wr + amp * np.sin(2 * np.pi * wheel_x / wl + phase)
        wr[-1] = wr[0]
        wheel_r = wr
    return Profile(distance_m=x, roughness_m=r, spec=spec, seed=seed,
                   wheel_distance_m=wheel_x, wheel_roughness_m=wheel_r)
