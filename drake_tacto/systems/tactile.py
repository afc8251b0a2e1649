"""The compliant tactile module's sensors as Drake systems (BioIn-Tacto-like).

Physics to signal, per module:

- the skin is a free body tied to its mount by a compliant structure (:class:`SkinConfig`: a
  linear bushing, or the same stiffness as implicit springs); contact with an object deforms it;
- barometer (MPL115A2-like, about 400 Hz): the normal load transmitted through the structure,
  i.e. the contact force on the skin along the module normal, low-passed by the polyurethane,
  plus a baseline, noise, 10-bit quantisation over 50–115 kPa;
- MARG chip (LSM9DS0-like, about 970 Hz) on the skin near the contact surface: the
  accelerometer and gyroscope of a point fixed on the skin body (so the chip moves, tilts and
  vibrates with the deformed structure), computed from the skin's state at every plant step
  with the formulas of Drake's ``Accelerometer`` and ``Gyroscope`` (a test holds the two to
  1e-9 on the same Diagram); the magnetometer is Earth's field expressed in the chip frame
  plus a hard-iron offset; bias, noise and saturation at ±2 g, ±245 dps, ±2 gauss.

Nothing reads an object's pose. Each stream has its own clock (rate offset per run, phase,
per-sample timing jitter) and its own timestamps.

Cost: Python callbacks cost about 0.1 ms each, so the per-tick work is done in C++ systems
(a multiplexer of the plant's ports and a zero-order hold that shifts the last N physics
ticks along at every plant step) and a single Python update every ``update_period_s``
processes the whole buffer for all modules and streams in one numba kernel, the chips'
accelerations and rates included: Drake's ``Accelerometer`` and ``Gyroscope`` per module
and tick cost about a fifth of the peg scene's sensing instructions (BENCHMARKS.md).
"""

import math
from dataclasses import dataclass, field

import numba
import numpy as np
from pydrake.geometry import ProximityProperties, RoleAssign, SceneGraph
from pydrake.math import RollPitchYaw
from pydrake.multibody.plant import MultibodyPlant
from pydrake.multibody.tree import LinearBushingRollPitchYaw, ModelInstanceIndex
from pydrake.systems.framework import (
    BasicVector,
    Context,
    DiagramBuilder,
    LeafSystem,
    NumericParameterIndex,
    OutputPort,
)
from pydrake.systems.primitives import Demultiplexer, Multiplexer, ZeroOrderHold

from drake_tacto.systems.blocks import BARO_CHANNELS, MARG_CHANNELS, BlockLayout

#: Per-module values buffered at every physics tick: skin state q (w, x, y, z, p_WS) and
#: v (ω_WS, v_WS, in W) [13], generalized contact force on the skin (torque, force in W) [6].
TICK_SIZE = 19
_Q, _V, _F = 0, 7, 13
#: Per-module record of the last tick of a block: the tick, then the chip's accelerometer [3]
#: and gyroscope [3] readings there, in the chip frame.
RECORD_SIZE = TICK_SIZE + 6
_ACC = TICK_SIZE

GRAVITY_M_S2 = 9.80665
MAX_SEED = 2**53 - 1
"""Largest noise seed: the seed is a Drake numeric parameter (a double), exact up to 2**53."""
MAX_RATE_SPREAD = 0.2
"""Largest relative spread of the modules' sample rates (``rate_spread``): each rate is drawn
as rate_hz·(1 + rate_spread·z) with z a standard normal clipped to ±4, so it stays positive."""


def fastest_rate_hz(rate_hz: float, rate_spread: float) -> float:
    """The highest rate [Hz] a module can draw: rate_hz·(1 + 4 rate_spread)."""
    return rate_hz * (1.0 + 4.0 * rate_spread)


def whole_steps(duration_s: float, step_s: float) -> int:
    """``duration_s`` / ``step_s`` if that is a whole number n ≥ 1 (to 1e-6 of a step), else 0."""
    if not step_s > 0:
        return 0
    n = round(duration_s / step_s)
    return n if n >= 1 and abs(duration_s / step_s - n) < 1e-6 else 0


def checked_seed(seed: int, key: str = "seed") -> int:
    """``seed`` as an int in 0 … MAX_SEED, or a ValueError naming ``key``."""
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or not 0 <= seed <= MAX_SEED:
        raise ValueError(f"{key} must be an integer in 0 … {MAX_SEED}, got {seed!r}")
    return int(seed)


@dataclass
class BarometerConfig:
    """MPL115A2-like barometer encapsulated in the module's base."""

    rate_hz: float = 400.0
    """Nominal sample rate [Hz] (the thesis measured 402 Hz)."""
    rate_spread: float = 0.01
    """Std of the per-run relative rate offset (rates varied between runs on the rig); at most
    :data:`MAX_RATE_SPREAD`."""
    jitter_s: float = 2.5e-4
    """Half-width of the uniform timing jitter of each sample [s] (kept below a quarter period)."""
    baseline_kPa: float = 101.3
    """Reading with no contact [kPa]: ambient pressure plus the encapsulation preload."""
    baseline_spread_kPa: float = 1.5
    """Std of each module's baseline offset [kPa]."""
    sensitivity_kPa_per_N: float = 1.6
    """Pressure rise per newton of normal load through the structure [kPa/N]."""
    time_constant_s: float = 0.004
    """First-order lag of the pressure transfer through the polyurethane [s]."""
    noise_kPa: float = 0.08
    """Std of the white noise on each sample [kPa] (about 1.3 counts)."""
    range_kPa: list[float] = field(default_factory=lambda: [50.0, 115.0])
    """Measurement range [kPa]; readings saturate at its ends."""
    bits: int = 10
    """ADC resolution; counts run 0 … 2**bits − 1 over the range."""


@dataclass
class MargConfig:
    """LSM9DS0-like MARG chip near the contact surface; chip frame C = skin body axes."""

    rate_hz: float = 970.0
    """Nominal sample rate [Hz] (the thesis measured 911–973.5 Hz)."""
    rate_spread: float = 0.02
    """Std of the per-run relative rate offset; at most :data:`MAX_RATE_SPREAD`."""
    jitter_s: float = 1.0e-4
    """Half-width of the uniform timing jitter [s]."""
    acc_noise_m_s2: float = 0.02
    """Accelerometer white noise std per sample [m/s²]."""
    acc_bias_m_s2: float = 0.05
    """Std of each module's accelerometer bias per axis [m/s²]."""
    acc_range_g: float = 2.0
    """Accelerometer full scale [g]."""
    gyro_noise_rad_s: float = 0.003
    """Gyroscope white noise std per sample [rad/s]."""
    gyro_bias_rad_s: float = 0.01
    """Std of each module's gyroscope bias per axis [rad/s]."""
    gyro_range_dps: float = 245.0
    """Gyroscope full scale [deg/s]."""
    mag_noise_gauss: float = 0.003
    """Magnetometer white noise std per sample [gauss]."""
    hard_iron_gauss: float = 0.05
    """Std of each module's hard-iron offset per axis [gauss]."""
    mag_range_gauss: float = 2.0
    """Magnetometer full scale [gauss]."""
    earth_field_W_gauss: list[float] = field(
        default_factory=lambda: [0.19394, 0.05882, -0.46463]
    )
    """Earth's field in the world frame W (x north, y west, z up) [gauss]; the default is the
    World Magnetic Model at St. John's, NL (the thesis rig), 2024-01-01."""


SKIN_COMPLIANCES = ("bushing", "springs")


@dataclass
class SkinConfig:
    """The compliant structure that ties a module's skin to its mount, and the skin's contact
    dissipation.

    Stiffness and damping act between the mount's ``skin_rest`` frame and the skin body
    frame S (axes x, y along the contact surface, z its outward normal); the defaults give
    about 1.3 mm of compression at 5 N and damping near 0.4 of critical for the 5 g skin.
    """

    compliance: str = "bushing"
    """How the structure is simulated. ``"bushing"``: Drake's ``LinearBushingRollPitchYaw``,
    an explicit force element, stable only for short plant steps (the builder refuses steps
    past :func:`max_bushing_step_s`, 1.2 ms for the defaults; `module_press` uses 1 ms).
    ``"springs"``: the same stiffness and damping as nine compliant distance constraints
    (three per axis, see :func:`skin_springs`) that SAP integrates implicitly, stable at 5 ms
    steps (the arm and peg scenes take 2.5 ms: the grasp differs at 4–5 ms; the gripper
    scene 1 ms); the two agree for small deflections."""
    force_stiffness_N_per_m: list[float] = field(default_factory=lambda: [4000.0] * 3)
    """Translational stiffness along S's x, y, z [N/m]."""
    torque_stiffness_Nm_per_rad: list[float] = field(default_factory=lambda: [0.1] * 3)
    """Torsional stiffness about S's x, y, z [N·m/rad]."""
    force_damping_Ns_per_m: list[float] = field(default_factory=lambda: [3.6] * 3)
    """Translational damping along S's x, y, z [N·s/m]."""
    torque_damping_Nms_per_rad: list[float] = field(default_factory=lambda: [1.2e-4] * 3)
    """Torsional damping about S's x, y, z [N·m·s/rad]."""
    hunt_crossley_dissipation_s_per_m: float | None = None
    """Hunt-Crossley dissipation of the skin's contact [s/m], a property of the skin's
    collision geometry (not of the structure above) that replaces the module model's (5 s/m
    in tactile_module.sdf); ``None`` keeps the model's. Used by the ``lagged`` and
    ``similar`` approximations only (``sap`` has its own dissipation; the scene refuses the
    pair). The chapter 2 gripper takes 300 (a lossy foam-like skin): with 5 s/m and the
    explicit bushing, its four-contact wrap of a rigid cylinder rocked two skins at
    250–430 Hz in a held grasp (accelerometer std up to 1.8 m/s², 0.1 now). At 300 s/m the
    damping equals the elastic force at 3.3 mm/s of normal approach, so a skin that is
    pressed or released at such speeds reads more, or less, than at rest."""


@dataclass
class TactileConfig:
    """Sensor models of every tactile module in a scene, and its skins' compliance."""

    barometer: BarometerConfig = field(default_factory=BarometerConfig)
    marg: MargConfig = field(default_factory=MargConfig)
    skin: SkinConfig = field(default_factory=SkinConfig)
    update_period_s: float = 0.05
    """Period of the batched Python update that turns buffered physics into samples [s]: the
    streams are delivered in blocks of this length (each sample keeps its own timestamp).
    Python callbacks cost ~0.1 ms each, so longer blocks cost less per simulated second."""
    noise_free: bool = False
    """Zero every noise, bias, offset, jitter and rate spread (quantisation stays)."""
    device_seed: int | None = None
    """Seed of the physical modules' constants: barometer baselines, MARG biases and hard
    iron. A rig keeps its modules, so every run of a dataset shares one value; ``None``
    draws them from the run's seed (each run a different set of modules). Clock rates,
    phases, jitter and noise always follow the run's seed."""


@dataclass(frozen=True)
class _ModuleParams:
    """Per-module constants drawn from the seed (rates, phases, offsets, biases)."""

    baro_period: np.ndarray
    baro_phase: np.ndarray
    baro_baseline: np.ndarray
    marg_period: np.ndarray
    marg_phase: np.ndarray
    acc_bias: np.ndarray
    gyro_bias: np.ndarray
    hard_iron: np.ndarray


def draw_module_params(config: TactileConfig, n_modules: int, seed: int) -> _ModuleParams:
    """Draw each module's clock and calibration constants.

    Baselines, biases and hard iron come from ``config.device_seed`` when it is set, else
    from ``seed``; the clocks (rates and phases) always come from ``seed`` (the run).
    """
    b, m = config.barometer, config.marg
    run = np.random.default_rng(np.random.SeedSequence([int(seed), 0x7AC70]))
    dev = run if config.device_seed is None else np.random.default_rng(
        np.random.SeedSequence([int(config.device_seed), 0xDE71CE]))
    nf = 0.0 if config.noise_free else 1.0
    for name, spread in (("barometer", b.rate_spread), ("marg", m.rate_spread)):
        if not 0.0 <= spread <= MAX_RATE_SPREAD:
            raise ValueError(f"tactile.{name}.rate_spread must be in [0, {MAX_RATE_SPREAD}], "
                             f"got {spread}")
    # |z| < 4 keeps every rate within rate·(1 ± 4 spread), positive, as the block sizes assume.
    baro_z = np.clip(run.standard_normal(n_modules), -4.0, 4.0)
    marg_z = np.clip(run.standard_normal(n_modules), -4.0, 4.0)
    baro_period = 1.0 / (b.rate_hz * (1.0 + nf * b.rate_spread * baro_z))
    marg_period = 1.0 / (m.rate_hz * (1.0 + nf * m.rate_spread * marg_z))
    baro_phase = run.uniform(0.25, 0.75, n_modules) * baro_period
    baro_baseline = b.baseline_kPa + nf * b.baseline_spread_kPa * dev.standard_normal(n_modules)
    marg_phase = run.uniform(0.25, 0.75, n_modules) * marg_period
    return _ModuleParams(
        baro_period=baro_period,
        baro_phase=baro_phase,
        baro_baseline=baro_baseline,
        marg_period=marg_period,
        marg_phase=marg_phase,
        acc_bias=nf * m.acc_bias_m_s2 * dev.standard_normal((n_modules, 3)),
        gyro_bias=nf * m.gyro_bias_rad_s * dev.standard_normal((n_modules, 3)),
        hard_iron=nf * m.hard_iron_gauss * dev.standard_normal((n_modules, 3)),
    )


# ----------------------------------------------------------------------------- numba kernels

@numba.njit(cache=True)
def _splitmix(x: np.uint64) -> np.uint64:
    x = x + np.uint64(0x9E3779B97F4A7C15)
    x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return x ^ (x >> np.uint64(31))


@numba.njit(cache=True)
def _uniform(seed: int, stream: int, module: int, channel: int, k: int) -> float:
    """Counter-based uniform draw in (0, 1): the same arguments always give the same value."""
    x = _splitmix(np.uint64(seed) * np.uint64(0x2545F4914F6CDD1D) + np.uint64(stream))
    x = _splitmix(x ^ (np.uint64(module) << np.uint64(40)) ^ (np.uint64(channel) << np.uint64(32)))
    x = _splitmix(x ^ np.uint64(k))
    return ((x >> np.uint64(11)) + 0.5) * (1.0 / 9007199254740992.0)


@numba.njit(cache=True)
def _normal(seed: int, stream: int, module: int, channel: int, k: int) -> float:
    u1 = _uniform(seed, stream, module, 2 * channel, k)
    u2 = _uniform(seed, stream, module, 2 * channel + 1, k)
    return math.sqrt(-2.0 * math.log(u1)) * math.cos(2.0 * math.pi * u2)


@numba.njit(cache=True)
def _sample_time(phase: float, period: float, jitter: float, seed: int, stream: int,
                 module: int, k: int) -> float:
    return phase + k * period + jitter * (2.0 * _uniform(seed, stream, module, 99, k) - 1.0)


@numba.njit(cache=True)
def _normal_load(tick: np.ndarray) -> float:
    """Contact load pressing the skin toward its mount [N] (−z of the skin frame)."""
    w, x, y, z = tick[0], tick[1], tick[2], tick[3]
    n = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    # Third column of R_WS (the skin's z axis in W).
    ez0 = 2.0 * (x * z + w * y)
    ez1 = 2.0 * (y * z - w * x)
    ez2 = 1.0 - 2.0 * (x * x + y * y)
    fz = ez0 * tick[_F + 3] + ez1 * tick[_F + 4] + ez2 * tick[_F + 5]
    return -fz if fz < 0.0 else 0.0


@numba.njit(cache=True)
def _rotation(w: float, x: float, y: float, z: float) -> tuple:
    """Rows of R_WS for the quaternion (w, x, y, z), normalised first."""
    n = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    return ((1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
            (2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
            (2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)))


@numba.njit(cache=True)
def _chip_imu(v_prev: np.ndarray, tick: np.ndarray, h: float, p_SC: np.ndarray,
              g_W: np.ndarray, out: np.ndarray) -> None:
    """Accelerometer [m/s²] and gyroscope [rad/s] of chip point C on the skin S, in S's axes.

    Drake's ``Accelerometer`` and ``Gyroscope`` at C: R_SW (a_WC − g_W) and R_SW ω_WS, with
    a_WC = a_WSo + α_WS × p_SC_W + ω_WS × (ω_WS × p_SC_W). The skin is a free body on the
    world, so its spatial acceleration is v̇, which a discrete plant defines as
    (v_{n+1} − v_n) / h: ``v_prev`` holds v_n (6), ``tick`` the state after the step.
    """
    R = _rotation(tick[0], tick[1], tick[2], tick[3])
    r0 = R[0][0] * p_SC[0] + R[0][1] * p_SC[1] + R[0][2] * p_SC[2]
    r1 = R[1][0] * p_SC[0] + R[1][1] * p_SC[1] + R[1][2] * p_SC[2]
    r2 = R[2][0] * p_SC[0] + R[2][1] * p_SC[1] + R[2][2] * p_SC[2]
    w0, w1, w2 = tick[_V], tick[_V + 1], tick[_V + 2]
    al0, al1, al2 = ((w0 - v_prev[0]) / h, (w1 - v_prev[1]) / h, (w2 - v_prev[2]) / h)
    # ω × r, then ω × (ω × r) and α × r.
    c0, c1, c2 = w1 * r2 - w2 * r1, w2 * r0 - w0 * r2, w0 * r1 - w1 * r0
    a0 = ((tick[_V + 3] - v_prev[3]) / h + (al1 * r2 - al2 * r1) + (w1 * c2 - w2 * c1)
          - g_W[0])
    a1 = ((tick[_V + 4] - v_prev[4]) / h + (al2 * r0 - al0 * r2) + (w2 * c0 - w0 * c2)
          - g_W[1])
    a2 = ((tick[_V + 5] - v_prev[5]) / h + (al0 * r1 - al1 * r0) + (w0 * c1 - w1 * c0)
          - g_W[2])
    for q in range(3):
        out[q] = R[0][q] * a0 + R[1][q] * a1 + R[2][q] * a2
        out[3 + q] = R[0][q] * w0 + R[1][q] * w1 + R[2][q] * w2


@numba.njit(cache=True)
def _clip(v: float, lim: float) -> float:
    return -lim if v < -lim else (lim if v > lim else v)


# Columns of the per-module parameter matrix and entries of the scalar parameter vector.
_MP_BARO_PERIOD, _MP_BARO_PHASE, _MP_BASELINE, _MP_MARG_PERIOD, _MP_MARG_PHASE = 0, 1, 2, 3, 4
_MP_ACC_BIAS, _MP_GYRO_BIAS, _MP_HARD_IRON, _MP_P_SC, _MP_SIZE = 5, 8, 11, 14, 17
(_C_BARO_JITTER, _C_SENSITIVITY, _C_ALPHA, _C_BARO_NOISE, _C_P_LO, _C_P_HI, _C_N_COUNTS,
 _C_MARG_JITTER, _C_ACC_NOISE, _C_ACC_RANGE, _C_GYRO_NOISE, _C_GYRO_RANGE, _C_MAG_NOISE,
 _C_MAG_RANGE, _C_B_W) = range(15)
_C_G_W = _C_B_W + 3  # B_W takes three entries, g_W the next three
_C_SIZE = _C_G_W + 3


@numba.njit(cache=True)
def _internal_layout(n_modules: int) -> tuple[int, int, int, int, int]:
    """Offsets in the internal state: init flag, prev records, low-pass, latest baro, latest marg."""
    prev = 1
    lp = prev + n_modules * RECORD_SIZE
    latest_baro = lp + n_modules
    latest_marg = latest_baro + 3 * n_modules
    return 0, prev, lp, latest_baro, latest_marg


@numba.njit(cache=True)
def process_ticks(ticks: np.ndarray, internal: np.ndarray, t_end: float, h: float, seed: int,
                  mp: np.ndarray, c: np.ndarray, baro_block: np.ndarray, max_baro: int,
                  marg_block: np.ndarray, max_marg: int) -> None:
    """Turn N buffered physics ticks into barometer and MARG samples for every module.

    ``ticks`` (N, n_modules, TICK_SIZE) holds the ticks at t_end − (N−1−i)·h. ``internal``
    (updated in place) holds the tick before them with its chip readings (``RECORD_SIZE``),
    the low-passed normal load and each module's latest samples. Samples whose timestamps
    fall in (t_end − N·h, t_end] are written into the flat blocks (layout:
    :class:`BlockLayout`), values interpolated linearly between ticks. ``mp`` holds
    per-module constants, ``c`` the scalar ones.
    """
    n_ticks, n_modules = ticks.shape[0], ticks.shape[1]
    _, o_prev, o_lp, o_lb, o_lm = _internal_layout(n_modules)
    t0 = t_end - n_ticks * h
    load = np.empty(n_ticks + 1)
    imu = np.empty((n_ticks + 1, 6))
    last_imu = np.empty((n_modules, 6))
    baro_block[:] = np.nan
    marg_block[:] = np.nan
    p_lo, p_hi, n_counts = c[_C_P_LO], c[_C_P_HI], c[_C_N_COUNTS]
    for m in range(n_modules):
        prev = internal[o_prev + m * RECORD_SIZE: o_prev + (m + 1) * RECORD_SIZE]
        # Chip readings at the tick before the block and at each of its ticks.
        imu[0] = prev[_ACC:_ACC + 6]
        for i in range(n_ticks):
            _chip_imu((prev if i == 0 else ticks[i - 1, m])[_V:_V + 6], ticks[i, m], h,
                      mp[m, _MP_P_SC:_MP_P_SC + 3], c[_C_G_W:_C_G_W + 3], imu[i + 1])
        # Barometer: low-passed normal load at each tick.
        load[0] = internal[o_lp + m]
        for i in range(n_ticks):
            load[i + 1] = load[i] + c[_C_ALPHA] * (_normal_load(ticks[i, m]) - load[i])
        internal[o_lp + m] = load[n_ticks]
        period, phase = mp[m, _MP_BARO_PERIOD], mp[m, _MP_BARO_PHASE]
        base = n_modules + m * max_baro * 3
        nb = 0
        k = max(0, int(math.floor((t0 - phase) / period)) - 1)
        while True:
            t = _sample_time(phase, period, c[_C_BARO_JITTER], seed, 1, m, k)
            if t > t_end:
                break  # timestamps increase with k: jitter < period / 4
            if t > t0 and nb < max_baro:
                s = (t - t0) / h
                j = min(int(s), n_ticks - 1)
                f = s - j
                value = load[j] * (1.0 - f) + load[j + 1] * f
                p = (mp[m, _MP_BASELINE] + c[_C_SENSITIVITY] * value
                     + c[_C_BARO_NOISE] * _normal(seed, 1, m, 0, k))
                p = min(max(p, p_lo), p_hi)
                counts = float(round((p - p_lo) / (p_hi - p_lo) * (n_counts - 1)))
                row = base + nb * 3
                baro_block[row] = t
                baro_block[row + 1] = counts
                baro_block[row + 2] = p_lo + counts * (p_hi - p_lo) / (n_counts - 1)
                for q in range(3):
                    internal[o_lb + 3 * m + q] = baro_block[row + q]
                nb += 1
            k += 1
        baro_block[m] = nb
        # MARG.
        period, phase = mp[m, _MP_MARG_PERIOD], mp[m, _MP_MARG_PHASE]
        base = n_modules + m * max_marg * 10
        nm = 0
        k = max(0, int(math.floor((t0 - phase) / period)) - 1)
        while True:
            t = _sample_time(phase, period, c[_C_MARG_JITTER], seed, 2, m, k)
            if t > t_end:
                break
            if t > t0 and nm < max_marg:
                s = (t - t0) / h
                j = min(int(s), n_ticks - 1)
                f = s - j
                a = prev if j == 0 else ticks[j - 1, m]
                b = ticks[j, m]
                row = base + nm * 10
                marg_block[row] = t
                for q in range(3):
                    acc = imu[j, q] * (1.0 - f) + imu[j + 1, q] * f + mp[m, _MP_ACC_BIAS + q]
                    marg_block[row + 1 + q] = _clip(
                        acc + c[_C_ACC_NOISE] * _normal(seed, 2, m, q, k), c[_C_ACC_RANGE])
                    gyr = (imu[j, 3 + q] * (1.0 - f) + imu[j + 1, 3 + q] * f
                           + mp[m, _MP_GYRO_BIAS + q])
                    marg_block[row + 4 + q] = _clip(
                        gyr + c[_C_GYRO_NOISE] * _normal(seed, 2, m, 3 + q, k), c[_C_GYRO_RANGE])
                R = _rotation(a[0] * (1.0 - f) + b[0] * f, a[1] * (1.0 - f) + b[1] * f,
                              a[2] * (1.0 - f) + b[2] * f, a[3] * (1.0 - f) + b[3] * f)
                # B_C = R_WCᵀ B_W (chip axes = skin axes): the columns of R_WC dotted with B_W.
                bw0, bw1, bw2 = c[_C_B_W], c[_C_B_W + 1], c[_C_B_W + 2]
                for q in range(3):
                    bc = R[0][q] * bw0 + R[1][q] * bw1 + R[2][q] * bw2
                    marg_block[row + 7 + q] = _clip(
                        bc + mp[m, _MP_HARD_IRON + q]
                        + c[_C_MAG_NOISE] * _normal(seed, 2, m, 6 + q, k), c[_C_MAG_RANGE])
                for q in range(10):
                    internal[o_lm + 10 * m + q] = marg_block[row + q]
                nm += 1
            k += 1
        marg_block[m] = nm
        last_imu[m] = imu[n_ticks]
    # Remember the newest tick and its chip readings for the next call's interpolation.
    for m in range(n_modules):
        for q in range(TICK_SIZE):
            internal[o_prev + m * RECORD_SIZE + q] = ticks[n_ticks - 1, m, q]
        for q in range(6):
            internal[o_prev + m * RECORD_SIZE + _ACC + q] = last_imu[m, q]


@numba.njit(cache=True)
def update_block(ticks_flat: np.ndarray, internal: np.ndarray, t_now: float, period: float,
                 h: float, seed: int, mp: np.ndarray, c: np.ndarray, baro_block: np.ndarray,
                 max_baro: int, marg_block: np.ndarray, max_marg: int) -> bool:
    """The bank's update at ``t_now`` = m·period − h/2: :func:`process_ticks` on the flat tick
    buffer, in place. False (nothing written) if a tick was never recorded: a zero-order
    hold that has not fired holds zeros, no unit quaternion.
    """
    n_modules = mp.shape[0]
    ticks = ticks_flat.reshape(-1, n_modules, TICK_SIZE)
    for i in range(ticks.shape[0]):
        for m in range(n_modules):
            if (ticks[i, m, _Q] == 0.0 and ticks[i, m, _Q + 1] == 0.0
                    and ticks[i, m, _Q + 2] == 0.0 and ticks[i, m, _Q + 3] == 0.0):
                return False
    t_end = np.round((t_now + 0.5 * h) / period) * period
    process_ticks(ticks, internal, t_end, h, seed, mp, c, baro_block, max_baro, marg_block,
                  max_marg)
    return True


# ----------------------------------------------------------------------------- Drake systems

class TactileSensorBank(LeafSystem):
    """Barometer and MARG streams of every tactile module, from buffered physics ticks.

    .. pydrake_system::

        name: TactileSensorBank
        input_ports:
        - physics_ticks
        - current_tick
        output_ports:
        - marg_samples
        - baro_samples
        - calibration
        - <module>.marg
        - <module>.barometer

    ``physics_ticks``: the last ``ticks_per_update`` ticks (oldest first) of
    ``TICK_SIZE`` values per module (see :data:`TICK_SIZE`). ``chip_offsets_m`` holds each
    chip's position p_SC [m] on its skin body S (the chip's axes are S's), ``gravity_W_m_s2``
    the plant's gravity [m/s²]. ``marg_samples`` and
    ``baro_samples`` are :class:`~drake_tacto.systems.blocks.BlockLayout` blocks of the samples
    produced during the last update period (MARG: t [s], acc [m/s²], gyro [rad/s], mag
    [gauss] in the chip frame; barometer: t [s], counts, pressure [kPa]).
    ``<module>.marg`` (10) and ``<module>.barometer`` (3) hold each module's latest sample.
    ``calibration`` (6 per module): the modules' gyroscope biases [rad/s] and hard-iron
    offsets [gauss] for the current seed, what a calibration of the device would measure
    (for :class:`~drake_tacto.systems.madgwick.MadgwickFilter`'s ``calibration`` input).

    Timing: with P the update period and h the plant step, the update at t = m·P − h/2
    publishes the samples with timestamps in ((m−1)·P, m·P]; tick i of ``physics_ticks`` is
    the plant's state at m·P − (N−1−i)·h (the state after the step that ends there).
    ``current_tick`` (one tick, evaluated live) is read once, at initialisation. Half a
    tick off the plant's steps, the update never shares an instant with a step, where its
    order against the buffer's update would depend on how the two event times (periods P
    and h) were rounded. A downstream system updating every P at offset 0 reads each block
    once, half a tick after it was published.

    The seed is a numeric parameter (``set_seed``): the same seed gives the same samples.
    """

    def __init__(self, *, module_names: list[str], config: TactileConfig, tick_s: float,
                 seed: int = 0, chip_offsets_m: list[list[float]] | None = None,
                 gravity_W_m_s2: tuple[float, float, float] = (0.0, 0.0, -GRAVITY_M_S2)) -> None:
        super().__init__()
        self.module_names = list(module_names)
        n = len(self.module_names)
        self.chip_offsets_m = np.zeros((n, 3)) if chip_offsets_m is None else np.array(
            chip_offsets_m, dtype=float)
        if self.chip_offsets_m.shape != (n, 3):
            raise ValueError(f"chip_offsets_m must hold one 3-vector per module ({n}), got "
                             f"shape {self.chip_offsets_m.shape}")
        self.gravity_W_m_s2 = np.array(gravity_W_m_s2, dtype=float)
        self.config = config
        self.tick_s = float(tick_s)
        self.ticks_per_update = whole_steps(config.update_period_s, tick_s)
        if not self.ticks_per_update:
            raise ValueError(f"tactile.update_period_s ({config.update_period_s} s) must be a "
                             f"positive whole number of plant steps ({tick_s} s)")
        self.update_period_s = self.ticks_per_update * self.tick_s
        n = len(self.module_names)
        b, m = config.barometer, config.marg
        nf = 0.0 if config.noise_free else 1.0
        for name, jitter, rate, spread in (("barometer", b.jitter_s, b.rate_hz, b.rate_spread),
                                           ("marg", m.jitter_s, m.rate_hz, m.rate_spread)):
            if rate <= 0 or nf * jitter >= 0.25 / fastest_rate_hz(rate, spread):
                raise ValueError(f"tactile.{name}: rate_hz must be positive and jitter_s below "
                                 f"a quarter of the shortest sample period, 1 / (4 rate_hz (1 + "
                                 f"4 rate_spread)) (got jitter_s {jitter}, rate_hz {rate}, "
                                 f"rate_spread {spread})")
        self.baro_layout = BlockLayout(
            n, int(self.update_period_s * fastest_rate_hz(b.rate_hz, nf * b.rate_spread)) + 3,
            len(BARO_CHANNELS))
        self.marg_layout = BlockLayout(
            n, int(self.update_period_s * fastest_rate_hz(m.rate_hz, nf * m.rate_spread)) + 3,
            len(MARG_CHANNELS))
        self._params_cache: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        _, _, _, self._o_lb, self._o_lm = _internal_layout(n)
        internal = np.zeros(self._o_lm + 10 * n)
        internal[self._o_lb:] = np.nan

        self._seed_index = self.DeclareNumericParameter(BasicVector([float(checked_seed(seed))]))
        self.DeclareVectorInputPort("physics_ticks", self.ticks_per_update * n * TICK_SIZE)
        self.DeclareVectorInputPort("current_tick", n * TICK_SIZE)
        self._internal = self.DeclareDiscreteState(internal)
        self._baro = self.DeclareDiscreteState(self.baro_layout.empty())
        self._marg = self.DeclareDiscreteState(self.marg_layout.empty())
        # Half a tick before a plant step: at a step, whether this update came before or
        # after the buffer's (period h) would hang on the rounding of the two event times.
        self.DeclareInitializationDiscreteUpdateEvent(self._initialize)
        self.DeclarePeriodicDiscreteUpdateEvent(
            self.update_period_s, self.update_period_s - 0.5 * self.tick_s, self._update)
        self.DeclareStateOutputPort("marg_samples", self._marg)
        self.DeclareStateOutputPort("baro_samples", self._baro)
        self.DeclareVectorOutputPort(
            "calibration", 6 * n, self._calc_calibration,
            prerequisites_of_calc={self.numeric_parameter_ticket(
                NumericParameterIndex(self._seed_index))})
        ticket = {self.discrete_state_ticket(self._internal)}
        for i, name in enumerate(self.module_names):
            lm, lb = self._o_lm + 10 * i, self._o_lb + 3 * i
            self.DeclareVectorOutputPort(
                f"{name}.marg", 10, lambda c, o, lm=lm: o.SetFromVector(
                    c.get_discrete_state(self._internal).value()[lm: lm + 10]),
                prerequisites_of_calc=ticket)
            self.DeclareVectorOutputPort(
                f"{name}.barometer", 3, lambda c, o, lb=lb: o.SetFromVector(
                    c.get_discrete_state(self._internal).value()[lb: lb + 3]),
                prerequisites_of_calc=ticket)

    def _calc_calibration(self, context: Context, output: BasicVector) -> None:
        seed = int(context.get_numeric_parameter(self._seed_index).GetAtIndex(0))
        mp, _ = self._packed_params(seed)
        output.SetFromVector(np.hstack([mp[:, _MP_GYRO_BIAS:_MP_GYRO_BIAS + 3],
                                        mp[:, _MP_HARD_IRON:_MP_HARD_IRON + 3]]).ravel())

    def set_seed(self, context: Context, seed: int) -> None:
        """Set the noise seed (0 … MAX_SEED) in this system's ``context``."""
        context.get_mutable_numeric_parameter(self._seed_index).SetAtIndex(
            0, float(checked_seed(seed)))

    def module_params(self, seed: int) -> _ModuleParams:
        """Per-module clocks and calibration constants for ``seed``."""
        return draw_module_params(self.config, len(self.module_names), seed)

    def _packed_params(self, seed: int) -> tuple[np.ndarray, np.ndarray]:
        """(per-module matrix, scalar vector) for the kernel, cached per seed."""
        if seed not in self._params_cache:
            p = self.module_params(seed)
            mp = np.zeros((len(self.module_names), _MP_SIZE))
            mp[:, _MP_BARO_PERIOD], mp[:, _MP_BARO_PHASE] = p.baro_period, p.baro_phase
            mp[:, _MP_BASELINE] = p.baro_baseline
            mp[:, _MP_MARG_PERIOD], mp[:, _MP_MARG_PHASE] = p.marg_period, p.marg_phase
            mp[:, _MP_ACC_BIAS:_MP_ACC_BIAS + 3] = p.acc_bias
            mp[:, _MP_GYRO_BIAS:_MP_GYRO_BIAS + 3] = p.gyro_bias
            mp[:, _MP_HARD_IRON:_MP_HARD_IRON + 3] = p.hard_iron
            mp[:, _MP_P_SC:_MP_P_SC + 3] = self.chip_offsets_m
            cfg, b, m = self.config, self.config.barometer, self.config.marg
            nf = 0.0 if cfg.noise_free else 1.0
            c = np.zeros(_C_SIZE)
            c[_C_BARO_JITTER], c[_C_SENSITIVITY] = nf * b.jitter_s, b.sensitivity_kPa_per_N
            c[_C_ALPHA] = 1.0 - math.exp(-self.tick_s / b.time_constant_s)
            c[_C_BARO_NOISE], c[_C_P_LO], c[_C_P_HI] = nf * b.noise_kPa, *b.range_kPa
            c[_C_N_COUNTS], c[_C_MARG_JITTER] = 2 ** b.bits, nf * m.jitter_s
            c[_C_ACC_NOISE], c[_C_ACC_RANGE] = nf * m.acc_noise_m_s2, m.acc_range_g * GRAVITY_M_S2
            c[_C_GYRO_NOISE] = nf * m.gyro_noise_rad_s
            c[_C_GYRO_RANGE] = math.radians(m.gyro_range_dps)
            c[_C_MAG_NOISE], c[_C_MAG_RANGE] = nf * m.mag_noise_gauss, m.mag_range_gauss
            c[_C_B_W:_C_B_W + 3] = m.earth_field_W_gauss
            c[_C_G_W:_C_G_W + 3] = self.gravity_W_m_s2
            if len(self._params_cache) >= 8:  # envs draw a seed per episode: keep a few
                self._params_cache.pop(next(iter(self._params_cache)))
            self._params_cache[seed] = (mp, c)
        return self._params_cache[seed]

    def _initialize(self, context, discrete_state) -> None:  # noqa: ANN001
        """Remember the current tick (the one before the first block); emit nothing.

        The chip readings there take the skin's acceleration as zero (no step before it).
        """
        n = len(self.module_names)
        tick = self.get_input_port(1).Eval(context).reshape(n, TICK_SIZE)
        internal = context.get_discrete_state(self._internal).value().copy()
        internal[0] = 1.0
        record = np.zeros((n, RECORD_SIZE))
        record[:, :TICK_SIZE] = tick
        for i in range(n):
            _chip_imu(tick[i, _V:_V + 6], tick[i], self.tick_s, self.chip_offsets_m[i],
                      self.gravity_W_m_s2, record[i, _ACC:])
        internal[1: 1 + n * RECORD_SIZE] = record.ravel()
        internal[1 + n * RECORD_SIZE: 1 + n * RECORD_SIZE + n] = [
            _normal_load(tick[i]) for i in range(n)]
        discrete_state.get_mutable_vector(self._internal).SetFromVector(internal)

    def _update(self, context, discrete_state) -> None:  # noqa: ANN001
        """At t = m·P − h/2: the block of samples in ((m−1)·P, m·P] (P the update period)."""
        internal = discrete_state.get_mutable_vector(self._internal).get_mutable_value()
        if internal[0] == 0.0:  # not initialised (an update forced without the Simulator)
            self._initialize(context, discrete_state)
            return
        # One kernel call writes the new state in place: each Python operation here costs
        # several microseconds in the loop, where the plant's step has evicted the caches.
        seed = int(context.get_numeric_parameter(self._seed_index).GetAtIndex(0))
        mp, c = self._packed_params(seed)
        if not update_block(self.get_input_port(0).Eval(context), internal, context.get_time(),
                            self.update_period_s, self.tick_s, seed, mp, c,
                            discrete_state.get_mutable_vector(self._baro).get_mutable_value(),
                            self.baro_layout.max_samples,
                            discrete_state.get_mutable_vector(self._marg).get_mutable_value(),
                            self.marg_layout.max_samples):
            raise ValueError(
                f"tactile sensors: at t = {context.get_time():.6f} s the tick buffer holds "
                f"ticks that were never recorded: a simulation must start at a multiple of "
                f"tactile.update_period_s ({self.update_period_s} s), e.g. at 0, or from the "
                f"discrete state of one that ran there")


#: Length of each compliant distance constraint of the ``springs`` compliance [m].
SPRING_LENGTH_M = 0.010


def skin_springs(config: SkinConfig) -> list[tuple[np.ndarray, np.ndarray, float, float]]:
    """The nine springs that give ``config``'s stiffness and damping, in the skin frame S.

    For each axis a, one spring along a through S's origin and a pair along a at ±r on the
    next axis b: the three carry a's translation, the pair alone the rotation about the third
    axis c. With r² = 2·max(k_c/k_a, d_c/d_a) (k stiffness, d damping; torsional over
    translational) every spring's constants are non-negative:
    pair k = k_c / (2 r²), centre k = k_a − k_c / r², and the same for damping. The springs
    are at their free length at rest, so they add no cross-coupling to first order.

    Returns (p_S of the mount end at rest, p_S of the skin end, stiffness [N/m],
    damping [N·s/m]) per spring; springs with neither stiffness nor damping are left out.
    """
    k, kt = config.force_stiffness_N_per_m, config.torque_stiffness_Nm_per_rad
    d, dt = config.force_damping_Ns_per_m, config.torque_damping_Nms_per_rad
    springs = []
    for a in range(3):
        b, c = (a + 1) % 3, (a + 2) % 3
        if d[a] <= 0 < dt[c]:
            raise ValueError(f"skin springs: torsional damping about axis {c} needs "
                             f"translational damping along axis {a} (the same springs carry both)")
        r2 = 2.0 * max(kt[c] / k[a], dt[c] / d[a] if d[a] > 0 else 0.0)
        pair_k, pair_d = kt[c] / (2.0 * r2), (dt[c] / (2.0 * r2) if d[a] > 0 else 0.0)
        legs = [(0.0, k[a] - 2.0 * pair_k, d[a] - 2.0 * pair_d)]
        legs += [(sign * math.sqrt(r2), pair_k, pair_d) for sign in (-1.0, 1.0)]
        for offset, stiffness, damping in legs:
            if stiffness <= 0.0 and damping <= 0.0:
                continue
            p_skin = np.zeros(3)
            p_skin[b] = offset
            p_mount = p_skin.copy()
            p_mount[a] -= SPRING_LENGTH_M
            springs.append((p_mount, p_skin, max(stiffness, 0.0), max(damping, 0.0)))
    return springs


def add_skin_compliance(plant: MultibodyPlant, instances: list[ModelInstanceIndex],
                        config: SkinConfig, skin_body_name: str = "skin") -> None:
    """Tie each module's skin to its mount (frame ``skin_rest``), before ``Finalize()``."""
    for instance in instances:
        rest = plant.GetFrameByName("skin_rest", instance)
        skin = plant.GetBodyByName(skin_body_name, instance)
        if config.compliance == "bushing":
            plant.AddForceElement(LinearBushingRollPitchYaw(
                rest, skin.body_frame(), config.torque_stiffness_Nm_per_rad,
                config.torque_damping_Nms_per_rad, config.force_stiffness_N_per_m,
                config.force_damping_Ns_per_m))
            continue
        X_MR = rest.GetFixedPoseInBodyFrame()  # skin_rest in the mount body's frame
        for p_RP, p_SQ, stiffness, damping in skin_springs(config):
            plant.AddDistanceConstraint(rest.body(), X_MR.multiply(p_RP), skin, p_SQ,
                                        SPRING_LENGTH_M, stiffness, damping)


def set_skin_dissipation(plant: MultibodyPlant, scene_graph: SceneGraph,
                         instances: list[ModelInstanceIndex], dissipation_s_per_m: float,
                         skin_body_name: str = "skin") -> None:
    """Replace the Hunt-Crossley dissipation [s/m] of every skin's collision geometries."""
    if not (math.isfinite(dissipation_s_per_m) and dissipation_s_per_m >= 0):
        raise ValueError(f"hunt_crossley_dissipation_s_per_m must be finite and >= 0, "
                         f"got {dissipation_s_per_m}")
    inspector = scene_graph.model_inspector()
    for instance in instances:
        skin = plant.GetBodyByName(skin_body_name, instance)
        for geometry_id in plant.GetCollisionGeometriesForBody(skin):
            props = ProximityProperties(inspector.GetProximityProperties(geometry_id))
            props.UpdateProperty("material", "hunt_crossley_dissipation",
                                 float(dissipation_s_per_m))
            scene_graph.AssignRole(plant.get_source_id(), geometry_id, props, RoleAssign.kReplace)


def max_bushing_step_s(plant: MultibodyPlant, instances: list[ModelInstanceIndex],
                       config: SkinConfig, skin_body_name: str = "skin") -> float:
    """Largest plant step [s] at which the explicit bushing stays stable, with a 20% margin.

    The plant applies the bushing's spring and damper from the step's start state
    (symplectic Euler with explicit damping), stable for ω·dt < 2(√(1 + ζ²) − ζ) in each of
    the skin's six spring-mass modes (ω = √(k/m), damping ratio ζ = d / (2√(k m))); 1.2 ms
    for the defaults.
    """
    context = plant.CreateDefaultContext()
    limit = math.inf
    for instance in instances:
        M = plant.GetBodyByName(skin_body_name, instance).CalcSpatialInertiaInBodyFrame(context)
        mass, inertia = M.get_mass(), M.CalcRotationalInertia().get_moments()
        modes = [(config.force_stiffness_N_per_m[a], config.force_damping_Ns_per_m[a], mass)
                 for a in range(3)]
        modes += [(config.torque_stiffness_Nm_per_rad[a], config.torque_damping_Nms_per_rad[a],
                   inertia[a]) for a in range(3)]
        for k, d, m in modes:
            omega, zeta = math.sqrt(k / m), d / (2.0 * math.sqrt(k * m))
            limit = min(limit, 0.8 * 2.0 * (math.sqrt(1.0 + zeta * zeta) - zeta) / omega)
    return limit


@dataclass
class TactileModuleHandles:
    """Plant handles of one tactile module."""

    name: str
    instance: ModelInstanceIndex
    skin_body_name: str = "skin"
    chip_frame_name: str = "chip"


def add_tactile_sensors(builder: DiagramBuilder, plant: MultibodyPlant,
                        modules: list[TactileModuleHandles], config: TactileConfig,
                        seed: int = 0) -> TactileSensorBank:
    """Wire the tick multiplexer, the tick buffer and the :class:`TactileSensorBank`.

    Per module: the skin's state and generalized contact force, multiplexed into
    ``TICK_SIZE`` values; a shift register of C++ systems keeps the last N ticks for the
    bank's batched update, which computes the chip's accelerometer and gyroscope readings
    from them (the skin must be a free body: its velocities are then ω_WS and v_WS).
    """
    tick_s = plant.time_step()
    if tick_s <= 0:
        raise ValueError("the tactile sensors need a discrete MultibodyPlant (time_step_s > 0)")
    if plant.GetUniquePeriodicDiscreteUpdateAttribute() is not None:
        # A step made as a discrete update would run beside the register's, from the state
        # before it: every tick one step old.
        raise ValueError("the tactile sensors need a plant whose step is an unrestricted "
                         "update (MultibodyPlantConfig.use_sampled_output_ports=True)")
    gravity = plant.gravity_field().gravity_vector()
    per_module, offsets = [], []
    for mod in modules:
        skin = plant.GetBodyByName(mod.skin_body_name, mod.instance)
        chip = plant.GetFrameByName(mod.chip_frame_name, mod.instance)
        X_BS = chip.GetFixedPoseInBodyFrame()
        # The kernel reads the magnetometer in the skin body's axes (the pose it logs), so
        # the chip must ride on the skin with the skin's orientation.
        if chip.body().index() != skin.index() or not X_BS.rotation().IsExactlyIdentity():
            raise ValueError(
                f"module {mod.name!r}: frame {mod.chip_frame_name!r} must be fixed to body "
                f"{mod.skin_body_name!r} without rotation (it is on {chip.body().name()!r}, "
                f"rpy {RollPitchYaw(X_BS.rotation()).vector().round(6).tolist()})"
            )
        if not skin.is_floating_base_body() or plant.num_positions(mod.instance) != 7:
            raise ValueError(f"module {mod.name!r}: body {mod.skin_body_name!r} must be the "
                             f"model instance's only free body (its state is the tick's)")
        offsets.append(X_BS.translation().tolist())
        per_module.append((plant.get_state_output_port(mod.instance),
                           plant.get_generalized_contact_forces_output_port(mod.instance)))
    bank = builder.AddNamedSystem(
        "tactile_sensors", TactileSensorBank(
            module_names=[m.name for m in modules], config=config, tick_s=tick_s, seed=seed,
            chip_offsets_m=offsets, gravity_W_m_s2=tuple(gravity)))
    width = len(modules) * TICK_SIZE
    # One multiplexer for every module's tick (a second level of per-module ones cost 2-4
    # more vector copies per tick). Per module: skin state 13, contact force 6.
    tick = builder.AddNamedSystem("tactile.tick", Multiplexer([13, 6] * len(modules)))
    for i, ports in enumerate(per_module):
        for j, port in enumerate(ports):
            builder.Connect(port, tick.get_input_port(2 * i + j))
    window = _tick_window(builder, tick.get_output_port(), bank.ticks_per_update, tick_s, width)
    builder.Connect(window, bank.get_input_port(0))
    builder.Connect(tick.get_output_port(), bank.get_input_port(1))
    return bank


def _tick_window(builder: DiagramBuilder, source: OutputPort, n: int, tick_s: float,
                 width: int) -> OutputPort:
    """The last ``n`` ticks of ``source``, oldest first: a shift register of C++ systems.

    One zero-order hold of ``n`` ticks updates with the plant: period one step, offset 0,
    the plant's own event time computed alike, so the two always share the instant, where
    the simulator runs the plant's step (an unrestricted update) before every discrete
    update. The hold then drops its oldest tick and appends ``source`` evaluated on the
    state after the step. One simulator stop per step, as for the bare plant.
    """
    register = builder.AddNamedSystem("tactile.tick_register",
                                      ZeroOrderHold(tick_s, n * width, 0.0))
    if n == 1:
        builder.Connect(source, register.get_input_port())
    else:
        kept = builder.AddNamedSystem("tactile.tick_kept", Demultiplexer([width, (n - 1) * width]))
        shifted = builder.AddNamedSystem("tactile.tick_shifted",
                                         Multiplexer([(n - 1) * width, width]))
        builder.Connect(register.get_output_port(), kept.get_input_port())
        builder.Connect(kept.get_output_port(1), shifted.get_input_port(0))
        builder.Connect(source, shifted.get_input_port(1))
        builder.Connect(shifted.get_output_port(), register.get_input_port())
    return register.get_output_port()
