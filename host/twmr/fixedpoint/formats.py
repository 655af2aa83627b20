"""Fixed-point formats for the discrete OISMC: range analysis, format proposal, gain quantisation (docs/fixed-point.md).

``fixed_point_design(design_file)`` turns a design into the integer
constants of the C core (``OismcConfig``, field names as in
``firmware/core/oismc.h``), refusing with a ``CodegenError`` that names the
signal and the numbers when the design cannot be implemented: a range that
does not fit its pinned format, a torque limit beyond the wire format, a
delta below one LSB of s, a gain overflowing its format or losing more than
one output LSB to quantisation, an unsupported sample time or an unstable
discrete loop.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from fractions import Fraction

import numpy as np

from twmr.control.designfile import RANGE_SIGNALS, DesignFile
from twmr.control.discrete import DiscreteDesign, discrete_design
from twmr.errors import CodegenError, DesignError, ParameterError, UsageError
from twmr.sim import sensors as sn
from twmr.sim.plant import plant as make_plant

#: Fraction bits of phi = s / (|s| + delta) (section 5 of the spec): |phi| <= 2^14.
PHI_FRAC = 14
#: Normalised magnitude bound of the relay: b_i <= 2^NORM_BITS.
NORM_BITS = 14
#: Smoothing codes of the C core (OISMC_SMOOTHING_*).
SMOOTHING_CODES = {"relay": 0, "saturation": 1, "sign": 2}
#: Discrete reaching law: refuse at or above this linearised gain Ts (k + eta/delta), warn above 1.
REACHING_LIMIT = 2.0
#: Bits of ``saturation_flags``.
FLAG_BITS = {
    **{f"e[{j}]": j for j in range(6)},
    "u_e[0]": 6,
    "u_e[1]": 7,
    "s[0]": 8,
    "s[1]": 9,
    "u_s[0]": 10,
    "u_s[1]": 11,
    "p[0]": 12,
    "p[1]": 13,
    "torque_raw[0]": 14,
    "torque_raw[1]": 15,
}
#: Refuse a map whose coefficient quantisation can move its output by more than this fraction of its range.
QUANT_ERROR_LIMIT = 2.0**-8
STATE_SIGNALS = ("tilt", "tilt_rate", "position_error", "velocity", "yaw_error", "yaw_rate")
_UNITS = {n: u for n, u, _ in RANGE_SIGNALS}


class FixedPointWarning(UserWarning):
    """A design implementable in fixed point but with a caveat (e.g. a chattering reaching law)."""


def wmax(bits: int) -> int:
    """Largest produced word value, 2^(bits-1) - 1 (the saturated set is symmetric)."""
    return (1 << (bits - 1)) - 1


def quantise(value: float, frac: int) -> int:
    """round-half-up(value * 2^frac) on the exact binary value of the float (the offline rounding)."""
    # Integers on the float's exact ratio n/d (d a power of two): the same value as
    # floor(Fraction(value) * 2**frac + 1/2), without Fraction's normalising gcd per operation (a
    # design quantises ~5000 coefficients: 2.9 s of a HIL run's start in the TCG guest with Fraction).
    n, d = value.as_integer_ratio()
    if frac >= 0:
        n <<= frac
    else:
        d <<= -frac
    return (2 * n + d) // (2 * d)


def propose_frac(range_value: float, margin: float, bits: int) -> int:
    """The largest f with WMAX * 2^-f >= range * margin (best precision that still holds the range)."""
    need = Fraction(range_value) * Fraction(margin)
    if need <= 0:
        raise CodegenError(f"range must be positive, got {range_value:g}")
    top = Fraction(wmax(bits))
    f = math.floor(math.log2(float(top / need)))
    while top * Fraction(2) ** (-f) < need:
        f -= 1
    while top * Fraction(2) ** (-(f + 1)) >= need:
        f += 1
    return f


@dataclass(frozen=True)
class SignalFormat:
    """One controller signal: its range (declared or derived), margin and fraction bits."""

    name: str
    unit: str
    range: float
    derived: bool
    frac: int
    pinned: bool
    bits: int

    @property
    def lsb(self) -> float:
        """Value of one LSB."""
        return 2.0**-self.frac

    @property
    def max_value(self) -> float:
        """Largest representable magnitude, WMAX * LSB."""
        return wmax(self.bits) * 2.0**-self.frac

    def to_dict(self) -> dict[str, object]:
        """JSON-friendly description."""
        return {
            "name": self.name,
            "unit": self.unit,
            "range": self.range,
            "derived": self.derived,
            "frac_bits": self.frac,
            "pinned": self.pinned,
            "lsb": self.lsb,
            "max": self.max_value,
        }


@dataclass(frozen=True)
class Term:
    """One input of a linear map: real coefficient, the input's LSB, type bound and declared range."""

    name: str
    coef: float
    lsb: float
    xmax: int
    range: float | None


@dataclass(frozen=True)
class LinearMap:
    """``y = narrow(sum_j c_j x_j, shift)``: integer coefficients in product format F (spec section 4)."""

    name: str
    out: str
    out_frac: int
    terms: tuple[Term, ...]
    product_frac: int
    coefs: tuple[int, ...]
    acc_bits: int
    coef_bits: int
    out_range: float = math.inf

    @property
    def shift(self) -> int:
        """Right shift from the product format to the output format."""
        return self.product_frac - self.out_frac

    def worst_case(self) -> int:
        """max |accumulator| + rounding constant over every possible input (<= ACCMAX by construction)."""
        rnd = (1 << (self.shift - 1)) if self.shift > 0 else 0
        return sum(abs(c) * t.xmax for c, t in zip(self.coefs, self.terms, strict=True)) + rnd

    def quantisation_error_lsb(self) -> float:
        """Worst output error from coefficient quantisation over the declared input ranges, in output LSB."""
        total = 0.0
        scale = 2.0**-self.product_frac
        for c, t in zip(self.coefs, self.terms, strict=True):
            if t.range is None:
                continue
            total += abs(c * scale - t.coef * t.lsb) * (t.range / t.lsb)
        return total * 2.0**self.out_frac

    def to_dict(self) -> dict[str, object]:
        """JSON-friendly description."""
        return {
            "name": self.name,
            "out": self.out,
            "product_frac": self.product_frac,
            "shift": self.shift,
            "coefs": list(self.coefs),
            "terms": [t.name for t in self.terms],
            "headroom_bits": math.log2(((1 << (self.acc_bits - 1)) - 1) / max(self.worst_case(), 1)),
            "quantisation_error_lsb": self.quantisation_error_lsb(),
        }


def build_map(
    name: str,
    out: str,
    out_frac: int,
    terms: tuple[Term, ...],
    *,
    coef_bits: int,
    acc_bits: int,
    check_error: bool,
    out_range: float = math.inf,
    max_frac: int | None = None,
) -> LinearMap:
    """Choose the product format F (largest that keeps every coefficient and the accumulator in range).

    F is at most ``max_frac`` when given (to share one shift between the two rows of a map) and at least
    ``out_frac + 1``: every narrowing shifts by at least one bit (the core's rounding needs it).

    Raises
    ------
    CodegenError
        when no F > the output's fraction bits exists (a gain overflows its format), or when
        ``check_error`` and coefficient quantisation could cost more than one output LSB and more than
        ``QUANT_ERROR_LIMIT`` of ``out_range``.
    """
    cmax = wmax(coef_bits)
    accmax = wmax(acc_bits)
    chosen: LinearMap | None = None
    top = out_frac + acc_bits - 2 if max_frac is None else min(max_frac, out_frac + acc_bits - 2)
    for f_prod in range(top, out_frac, -1):
        coefs = tuple(quantise(t.coef * t.lsb, f_prod) for t in terms)
        if any(abs(c) > cmax for c in coefs):
            continue
        m = LinearMap(name, out, out_frac, terms, f_prod, coefs, acc_bits, coef_bits, out_range)
        if m.worst_case() <= accmax:
            chosen = m
            break
    if chosen is None:
        big = max(terms, key=lambda t: abs(t.coef * t.lsb) * t.xmax)
        raise CodegenError(
            f"{name}: gain {big.name} = {big.coef:.6g} overflows its format: with {out} at 2^-{out_frac} the "
            f"coefficient needs {math.log2(max(abs(big.coef * big.lsb) * 2.0**out_frac, 1e-300)):.1f} bits "
            f"and the worst case {math.log2(max(abs(big.coef * big.lsb) * big.xmax * 2.0**out_frac, 1e-300)):.1f} "
            f"accumulator bits, more than {coef_bits} / {acc_bits} allow"
        )
    for c, t in zip(chosen.coefs, terms, strict=True):
        if c == 0 and t.coef != 0.0 and t.range is not None and abs(t.coef) * t.range >= 2.0**-out_frac:
            raise CodegenError(
                f"{name}: gain {t.name} = {t.coef:.6g} quantises to 0 at product format 2^-{chosen.product_frac} "
                f"(its contribution reaches {abs(t.coef) * t.range:.3g}, one LSB of {out} is {2.0**-out_frac:.3g})"
            )
    if check_error:
        err = chosen.quantisation_error_lsb()
        if err > 1.0 and err * 2.0**-out_frac > QUANT_ERROR_LIMIT * out_range:
            raise CodegenError(
                f"{name}: gain quantisation can move {out} by {err:.3g} LSB = {err * 2.0**-out_frac:.3g} over the "
                f"declared ranges, more than {QUANT_ERROR_LIMIT:.3g} of its range {out_range:.4g}; "
                "widen the word length or narrow the ranges"
            )
    return chosen


@dataclass(frozen=True)
class OismcConfig:
    """``oismc_config`` of firmware/core/oismc.h as Python ints (same field names).

    ``word_bits`` and the ``*_shift`` fields are not struct members in C but the compile-time constants
    ``OISMC_WORD_BITS`` and ``OISMC_SHIFT_*`` of the generated header (constant shifts compile to a few
    instructions on a Cortex-M4, variable 64-bit shifts to a dozen).
    """

    word_bits: int
    in_tilt_pitch: int
    in_rate_pitch_rate: int
    in_pos_enc_left: int
    in_pos_enc_right: int
    in_pos_pitch: int
    in_pos_ref: int
    in_vel_speed_left: int
    in_vel_speed_right: int
    in_vel_pitch_rate: int
    in_yaw_enc_left: int
    in_yaw_enc_right: int
    in_yaw_ref: int
    in_yaw_rate: int
    in_shift: tuple[int, ...]
    ue_e: tuple[tuple[int, ...], ...]
    ue_shift: int
    s_e: tuple[tuple[int, ...], ...]
    s_s: tuple[int, ...]
    s_p: tuple[int, ...]
    s_shift: int
    us_phi: tuple[tuple[int, ...], ...]
    us_s: tuple[tuple[int, ...], ...]
    us_shift: int
    t_ue: tuple[int, ...]
    t_us: tuple[int, ...]
    t_shift: int
    p_e: tuple[tuple[int, ...], ...]
    p_ue: tuple[tuple[int, ...], ...]
    p_shift: int
    design_tag: int
    delta_raw: int
    torque_limit_raw: int
    smoothing: int

    #: C field order (the generated initializer and the twin follow it).
    C_FIELDS = (
        "design_tag",
        "in_tilt_pitch",
        "in_rate_pitch_rate",
        "in_pos_enc_left",
        "in_pos_enc_right",
        "in_pos_pitch",
        "in_pos_ref",
        "in_vel_speed_left",
        "in_vel_speed_right",
        "in_vel_pitch_rate",
        "in_yaw_enc_left",
        "in_yaw_enc_right",
        "in_yaw_ref",
        "in_yaw_rate",
        "ue_e",
        "s_e",
        "s_s",
        "s_p",
        "us_phi",
        "us_s",
        "t_ue",
        "t_us",
        "p_e",
        "p_ue",
        "delta_raw",
        "torque_limit_raw",
        "smoothing",
    )
    #: The OISMC_SHIFT_* macros: (macro suffix, field, index or None).
    SHIFT_MACROS = (
        *((f"IN{j}", "in_shift", j) for j in range(6)),
        ("UE", "ue_shift", None),
        ("S", "s_shift", None),
        ("US", "us_shift", None),
        ("T", "t_shift", None),
        ("P", "p_shift", None),
    )


@dataclass(frozen=True)
class FixedPointDesign:
    """Everything codegen and the twin need: the design, its discrete form, formats, maps and the C constants."""

    design: DesignFile
    dd: DiscreteDesign
    word_bits: int
    signals: dict[str, SignalFormat]
    maps: dict[str, LinearMap]
    config: OismcConfig

    @property
    def acc_bits(self) -> int:
        """Accumulator width of the core maps."""
        return 2 * self.word_bits

    @property
    def s_frac(self) -> int:
        """Fraction bits of s (OISMC_S_FRAC_BITS): s value = s_raw * 2^-s_frac N*m*s."""
        return self.signals["s"].frac

    def to_dict(self) -> dict[str, object]:
        """JSON-friendly report (formats, maps, headroom, quantisation error)."""
        return {
            "word_bits": self.word_bits,
            "acc_bits": self.acc_bits,
            "sha256": self.design.sha256(),
            "signals": {k: v.to_dict() for k, v in self.signals.items()},
            "maps": {k: v.to_dict() for k, v in self.maps.items()},
            "delta_raw": self.config.delta_raw,
            "torque_limit_raw": self.config.torque_limit_raw,
            "spectral_radius": self.dd.spectral_radius(),
            "reaching_gain": self.dd.reaching_gain(),
        }


def discrete_from_file(df: DesignFile) -> DiscreteDesign:
    """The float discrete design of a design file (CodegenError for Ts / stability / parameter problems)."""
    try:
        p = make_plant(df.plant)
        return discrete_design(
            p,
            df.ts_s,
            nominal=df.nominal,  # type: ignore[arg-type]
            method=df.method,  # type: ignore[arg-type]
            lqr_weights=df.lqr_weights,  # type: ignore[arg-type]
            q=df.q,
            r=df.r,
            poles=df.poles_complex,
            eta=df.eta,
            k_s=df.k,
            delta=df.delta,
            smoothing=df.smoothing,  # type: ignore[arg-type]
            torque_limit_nm=df.torque_limit_nm,
            disturbance_estimate=df.disturbance_estimate,
            sliding=df.sliding,
        )
    except (DesignError, ParameterError, UsageError) as exc:
        raise CodegenError(f"{df.source}: {exc}") from None


def _signal(df: DesignFile, name: str, range_value: float, derived: bool, bits: int) -> SignalFormat:
    unit = _UNITS[name]
    if name in df.formats:
        f = df.formats[name]
        top = Fraction(wmax(bits)) * Fraction(2) ** (-f)
        need = Fraction(range_value) * Fraction(df.margin)
        if top < need:
            raise CodegenError(
                f"{df.source}: range of {name} ({range_value:.6g} {unit} x margin {df.margin:g} = {float(need):.6g}) "
                f"is not representable in {bits}-bit format 2^-{f} (max {float(top):.6g})"
            )
        return SignalFormat(name, unit, range_value, derived, f, True, bits)
    return SignalFormat(name, unit, range_value, derived, propose_frac(range_value, df.margin, bits), False, bits)


def fixed_point_design(df: DesignFile) -> FixedPointDesign:
    """Range analysis, format proposal and gain quantisation for design ``df`` (spec sections 2-5).

    Raises
    ------
    CodegenError
        naming the signal and the numbers when the design cannot be implemented.
    """
    if df.smoothing not in SMOOTHING_CODES:
        raise CodegenError(
            f"{df.source}: smoothing {df.smoothing!r} has no fixed-point implementation; "
            f"choose one of {', '.join(SMOOTHING_CODES)}"
        )
    if df.disturbance_estimate:
        raise CodegenError(
            f"{df.source}: disturbance_estimate = true exists in the float reference only "
            "(it amplifies sensor quantisation; see docs/fixed-point.md)"
        )
    dd = discrete_from_file(df)
    bits = df.word_bits
    acc = 2 * bits
    wb = 1 << (bits - 1)
    reach = dd.reaching_gain()
    if df.sliding and reach >= REACHING_LIMIT:
        raise CodegenError(
            f"{df.source}: the discrete reaching law is unstable: Ts (k + eta/delta) = {df.ts_s:g} x "
            f"({df.k:g} + {df.eta:g}/{df.delta:g}) = {reach:.3f} >= {REACHING_LIMIT:g}"
        )
    if df.sliding and reach > 1.0:
        warnings.warn(
            f"Ts (k + eta/delta) = {reach:.3f} > 1: the sliding variable changes sign every sample (chattering)",
            FixedPointWarning,
            stacklevel=2,
        )
    lim = df.torque_limit_nm
    torque_max = sn.INT16_MAX * sn.TORQUE_LSB_NM
    if not (0 < lim <= torque_max):
        raise CodegenError(
            f"{df.source}: torque limit {lim:g} N*m is outside the wire range of torque_raw (0, {torque_max:g}] N*m"
        )
    limit_raw = quantise(lim, sn.TORQUE_FRAC)
    if limit_raw < 1:
        raise CodegenError(f"{df.source}: torque limit {lim:g} N*m is below one torque LSB ({sn.TORQUE_LSB_NM:g} N*m)")

    # --- ranges: declared, then derived by interval arithmetic through the maps ------------------
    r_m = dd.plant.params.r_m
    d_m = dd.plant.params.d_m
    speed_range = (sn.INT16_MAX + 1) * sn.SPEED_LSB_RADPS
    rate_range = (sn.INT16_MAX + 1) * sn.RATE_LSB_RADPS
    ranges = dict(df.ranges)
    derived: dict[str, bool] = {n: ranges[n] is None for n in ranges}
    if ranges["velocity"] is None:
        ranges["velocity"] = r_m * (speed_range + rate_range)
    r_e = np.array([float(ranges[n]) for n in STATE_SIGNALS])  # type: ignore[arg-type]
    if ranges["u_e"] is None:
        ranges["u_e"] = float((np.abs(dd.k) @ r_e).max())
    r_ue = float(ranges["u_e"])  # type: ignore[arg-type]
    if ranges["u_s"] is None:
        s_range = float(ranges["s"])  # type: ignore[arg-type]
        ranges["u_s"] = float((np.abs(dd.m) @ np.full(2, df.eta + df.k * s_range)).max()) if df.sliding else 1.0
    if ranges["p"] is None:
        ranges["p"] = float((np.abs(dd.g_phi) @ r_e + np.abs(dd.g_gam) @ np.full(2, r_ue)).max())
    signals = {n: _signal(df, n, float(ranges[n]), derived[n], bits) for n in ranges}  # type: ignore[arg-type]

    f_e = [signals[n].frac for n in STATE_SIGNALS]
    f_ue, f_s, f_p, f_us = signals["u_e"].frac, signals["s"].frac, signals["p"].frac, signals["u_s"].frac
    r_us = signals["u_s"].range
    delta_raw = quantise(df.delta, f_s)
    if delta_raw < 1:
        raise CodegenError(
            f"{df.source}: delta = {df.delta:g} is below one LSB of s (2^-{f_s} = {2.0**-f_s:.3g} N*m*s at "
            f"{bits} bits for the s range {signals['s'].range:g}): division by |s| + delta could reach zero"
        )
    if delta_raw > wmax(bits):
        raise CodegenError(
            f"{df.source}: delta = {df.delta:g} exceeds the s format's maximum {signals['s'].max_value:g}"
        )

    # --- the input stage: int32 coefficients, int64 accumulators (the wire carries int32) --------
    w16, w32 = 1 << 15, 1 << 31
    lp, lr, ls = sn.PITCH_LSB_RAD, sn.RATE_LSB_RADPS, sn.SPEED_LSB_RADPS
    le, lpr, lhr = sn.ENC_LSB_RAD, sn.POSITION_REF_LSB_M, sn.HEADING_REF_LSB_RAD
    in_terms: list[tuple[Term, ...]] = [
        (Term("pitch", 1.0, lp, w16, None),),
        (Term("pitch_rate", 1.0, lr, w16, None),),
        (
            Term("enc_left", r_m / 2, le, w32, None),
            Term("enc_right", r_m / 2, le, w32, None),
            Term("pitch", r_m, lp, w16, None),
            Term("position_ref", -1.0, lpr, w32, None),
        ),
        (
            Term("speed_left", r_m / 2, ls, w16, None),
            Term("speed_right", r_m / 2, ls, w16, None),
            Term("pitch_rate", r_m, lr, w16, None),
        ),
        (
            Term("enc_left", r_m / d_m, le, w32, None),
            Term("enc_right", -r_m / d_m, le, w32, None),
            Term("heading_ref", -1.0, lhr, w16, None),
        ),
        (Term("yaw_rate", 1.0, lr, w16, None),),
    ]
    maps: dict[str, LinearMap] = {}
    for j, terms in enumerate(in_terms):
        maps[f"IN{j}"] = build_map(f"IN{j}", f"e[{j}]", f_e[j], terms, coef_bits=32, acc_bits=64, check_error=False)

    # --- the core maps: W-bit coefficients, 2W-bit accumulators ------------------------------------
    e_terms = [(f"e[{j}]", 2.0 ** -f_e[j], float(r_e[j])) for j in range(6)]
    neg_k = -dd.k
    m_mat = dd.m
    sl = 1.0 if df.sliding else 0.0
    r_s, r_p = signals["s"].range, signals["p"].range
    core = {"coef_bits": bits, "acc_bits": acc, "check_error": True}
    for i in range(2):
        maps[f"UE{i}"] = build_map(
            f"UE{i}",
            f"u_e[{i}]",
            f_ue,
            tuple(
                Term(f"-K[{i}][{j}] * {n}", float(neg_k[i, j]), lsb, wb, rg) for j, (n, lsb, rg) in enumerate(e_terms)
            ),
            out_range=r_ue,
            **core,  # type: ignore[arg-type]
        )
    for i in range(2):
        maps[f"S{i}"] = build_map(
            f"S{i}",
            f"s[{i}]",
            f_s,
            (
                *(Term(f"G[{i}][{j}] * {n}", float(dd.g[i, j]), lsb, wb, rg) for j, (n, lsb, rg) in enumerate(e_terms)),
                Term(f"s[{i}]", 1.0, 2.0**-f_s, wb, r_s),
                Term(f"-p[{i}]", -1.0, 2.0**-f_p, wb, r_p),
            ),
            out_range=r_s,
            **core,  # type: ignore[arg-type]
        )
    for i in range(2):
        maps[f"US{i}"] = build_map(
            f"US{i}",
            f"u_s[{i}]",
            f_us,
            tuple(
                Term(f"-eta M[{i}][{j}] * phi[{j}]", -sl * df.eta * float(m_mat[i, j]), 2.0**-PHI_FRAC, wb, 1.0)
                for j in range(2)
            )
            + tuple(
                Term(f"-k M[{i}][{j}] * s[{j}]", -sl * df.k * float(m_mat[i, j]), 2.0**-f_s, wb, r_s) for j in range(2)
            ),
            out_range=r_us,
            **core,  # type: ignore[arg-type]
        )
    for i in range(2):
        maps[f"T{i}"] = build_map(
            f"T{i}",
            f"torque_raw[{i}]",
            sn.TORQUE_FRAC,
            (Term(f"u_e[{i}]", 1.0, 2.0**-f_ue, wb, r_ue), Term(f"u_s[{i}]", 1.0, 2.0**-f_us, wb, r_us)),
            out_range=lim,
            **core,  # type: ignore[arg-type]
        )
    for i in range(2):
        maps[f"P{i}"] = build_map(
            f"P{i}",
            f"p[{i}]",
            f_p,
            tuple(
                Term(f"(G Phi)[{i}][{j}] * {n}", float(dd.g_phi[i, j]), lsb, wb, rg)
                for j, (n, lsb, rg) in enumerate(e_terms)
            )
            + tuple(
                Term(f"(G Gam)[{i}][{j}] * u_e[{j}]", float(dd.g_gam[i, j]), 2.0**-f_ue, wb, r_ue) for j in range(2)
            ),
            out_range=r_p,
            **core,  # type: ignore[arg-type]
        )
    # One shift per map (both rows): the core uses it as a compile-time constant (OISMC_SHIFT_*).
    for kind in ("UE", "S", "US", "T", "P"):
        f_common = min(maps[f"{kind}0"].product_frac, maps[f"{kind}1"].product_frac)
        for i in range(2):
            m = maps[f"{kind}{i}"]
            if m.product_frac != f_common:
                maps[m.name] = build_map(
                    m.name,
                    m.out,
                    m.out_frac,
                    m.terms,
                    out_range=m.out_range,
                    max_frac=f_common,
                    **core,  # type: ignore[arg-type]
                )
        if maps[f"{kind}0"].shift != maps[f"{kind}1"].shift:
            raise CodegenError(
                f"{kind}: the two rows need different shifts ({maps[f'{kind}0'].shift}, {maps[f'{kind}1'].shift})"
            )
    # Setpoints must not kick s: the position / yaw columns of G and G Phi are exactly zero.
    for name in ("S0", "S1", "P0", "P1"):
        for j in (2, 4):
            if maps[name].coefs[j] != 0:
                raise CodegenError(f"{name}: the {STATE_SIGNALS[j]} coefficient is {maps[name].coefs[j]}, must be 0")

    c = maps
    cfg = OismcConfig(
        word_bits=bits,
        in_tilt_pitch=c["IN0"].coefs[0],
        in_rate_pitch_rate=c["IN1"].coefs[0],
        in_pos_enc_left=c["IN2"].coefs[0],
        in_pos_enc_right=c["IN2"].coefs[1],
        in_pos_pitch=c["IN2"].coefs[2],
        in_pos_ref=c["IN2"].coefs[3],
        in_vel_speed_left=c["IN3"].coefs[0],
        in_vel_speed_right=c["IN3"].coefs[1],
        in_vel_pitch_rate=c["IN3"].coefs[2],
        in_yaw_enc_left=c["IN4"].coefs[0],
        in_yaw_enc_right=c["IN4"].coefs[1],
        in_yaw_ref=c["IN4"].coefs[2],
        in_yaw_rate=c["IN5"].coefs[0],
        in_shift=tuple(c[f"IN{j}"].shift for j in range(6)),
        ue_e=tuple(c[f"UE{i}"].coefs for i in range(2)),
        ue_shift=c["UE0"].shift,
        s_e=tuple(c[f"S{i}"].coefs[:6] for i in range(2)),
        s_s=tuple(c[f"S{i}"].coefs[6] for i in range(2)),
        s_p=tuple(c[f"S{i}"].coefs[7] for i in range(2)),
        s_shift=c["S0"].shift,
        us_phi=tuple(c[f"US{i}"].coefs[0:2] for i in range(2)),
        us_s=tuple(c[f"US{i}"].coefs[2:4] for i in range(2)),
        us_shift=c["US0"].shift,
        t_ue=tuple(c[f"T{i}"].coefs[0] for i in range(2)),
        t_us=tuple(c[f"T{i}"].coefs[1] for i in range(2)),
        t_shift=c["T0"].shift,
        p_e=tuple(c[f"P{i}"].coefs[:6] for i in range(2)),
        p_ue=tuple(c[f"P{i}"].coefs[6:8] for i in range(2)),
        p_shift=c["P0"].shift,
        design_tag=int(df.sha256()[:8], 16),
        delta_raw=delta_raw,
        torque_limit_raw=limit_raw,
        smoothing=SMOOTHING_CODES[df.smoothing],
    )
    return FixedPointDesign(df, dd, bits, signals, maps, cfg)
