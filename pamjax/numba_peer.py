"""The POARC closed loop in Numba: the strongest CPU peer of ``pamjax bench``.

What a Python engineer who wants speed without JAX would write: one ``numba.njit`` kernel per
sample, scalar loops over the three muscles, no temporaries in the time loop, and the batch
split over the cores by ``numba.prange`` (every sample is independent, so the parallelism is
perfect). It is the same closed loop as :mod:`pamjax.numpy_closed_loop` — POARC with exact
valves and saturations, the plant integrated by RK4 with the friction's excess stiffness as a
2×2 integrating factor on the merged grid of uniform steps and valve switching instants — and
``tests/test_bench.py`` checks the two sample by sample.

Differences from the NumPy peer, all in the peer's favour or neutral:

* each sample may have its own rig (the benchmark gives both peers the rigs JAX gets: drawn
  from the default uncertainty set, with the controller on the nominal model);
* zero-length pieces of the merged grid (a closing time on a grid point, a zero command) are
  skipped: with h = 0 the step is the identity, so the result is the same;
* the angle noise is drawn up front from the same NumPy generator in the same order, so the two
  peers see the same draws.

The directional derivatives the POARC needs ((∂ω/∂x1)·x2 and v̇_dc of Eq. (28)) are complex
steps, as in the NumPy peer: Numba compiles the model terms once for float and once for
complex arguments. Numba is an optional dependency (``pip install numba``); importing this
module without it raises ImportError with that hint.
"""

from __future__ import annotations

import collections
import math

import numpy as np

try:
    import numba
except ImportError as e:  # pragma: no cover - exercised only without numba
    raise ImportError("the Numba peer needs numba: pip install numba (or pip install -e '.[bench]')") from e

from pamjax import numpy_closed_loop as ncl
from pamjax.params import get_path

# ---- parameters as flat vectors (Numba takes arrays, not dataclasses) ------------------------

PLANT = (
    "geometry.r_base",
    "geometry.r_platform",
    "geometry.platform_offset",
    "geometry.pole_height",
    "geometry.fitting_length",
    "muscle.rest_length",
    "muscle.alpha0",
    "muscle.diameter",
    "muscle.k",
    "muscle.c1",
    "muscle.c2",
    "muscle.contraction_max",
    "muscle.stop_stiffness",
    "muscle.friction_coulomb",
    "muscle.friction_coulomb_per_pa",
    "muscle.friction_vs",
    "muscle.friction_viscous",
    "muscle.volume_scale",
    "muscle.volume_curvature",
    "muscle.dead_volume",
    "body.inertia_xx",
    "body.inertia_yy",
    "body.inertia_zz",
    "body.mass",
    "body.gravity",
    "body.com_x",
    "body.com_y",
    "body.com_z",
    "disturbance.torque_x",
    "disturbance.torque_y",
    "gas.p_atm",
    "gas.supply",
    "gas.lambda_b_charge",
    "gas.lambda_b_exhaust",
    "gas.lambda_a",
    "gas.gas_constant",
    "gas.temperature",
    "valve.critical_ratio",
    "valve.laminar_ratio",
    "valve.conductance",
    "valve.rho0",
    "valve.t_ref",
    "valve.t_on",
    "valve.t_off",
    "sensors.angle_quantum",
    "sensors.angle_noise",
    "sensors.dither_amplitude",
    "sensors.dither_start",
    "sensors.dither_duration",
)
(
    R_BASE,
    R_PLAT,
    OFFSET,
    POLE,
    FIT,
    L0,
    ALPHA0,
    DIAM,
    KT,
    C1,
    C2,
    CMAX,
    STOP,
    FC0,
    FC1,
    VS,
    FV,
    VSCALE,
    VCURV,
    VDEAD,
    IXX,
    IYY,
    IZZ,
    MASS,
    GRAV,
    KX,
    KY,
    KZ,
    DTX,
    DTY,
    PATM,
    SUPPLY,
    LCHG,
    LEXH,
    LA,
    RGAS,
    TEMP,
    CRIT,
    LAM,
    COND,
    RHO0,
    TREF,
    TON,
    TOFF,
    QUANT,
    NOISE,
    DITH,
    DSTART,
    DDUR,
) = range(len(PLANT))
# constants derived from them once per rig (what a speed-minded hand would hoist out of the loop)
DERIVED = ("area_a", "area_b", "cos2_alpha0", "v0", "flow_k", "psi_laminar")
(AREA_A, AREA_B, CA2, V0, FLOWK, PSIL) = range(len(PLANT), len(PLANT) + len(DERIVED))

# scalar gains, then the (2,) ones
GAINS = ("k", "kc", "k2", "k3", "gamma3", "eps2", "eps3", "beta3_min", "beta3_max", "zeta_err_max", "dv_max", "p_ref")
(GK, GKC, GK2, GK3, GG3, GE2, GE3, GB3MIN, GB3MAX, GZMAX, GDV, GPREF) = range(len(GAINS))
GAINS2 = ("gamma2", "beta2_min", "beta2_max")

RK4_STIFFNESS_MARGIN = ncl.RK4_STIFFNESS_MARGIN
_H = 1e-30  # complex step
_C, _S = np.cos(np.deg2rad([90.0, 210.0, 330.0])), np.sin(np.deg2rad([90.0, 210.0, 330.0]))


def pack_rigs(rig, batch: int) -> np.ndarray:
    """(batch, len(PLANT)) float64: a rig's leaves, scalars broadcast, (batch,) leaves per sample."""
    cols = []
    for path in PLANT:
        v = np.asarray(get_path(rig, path), dtype=np.float64)
        if v.ndim > 1 or (v.ndim == 1 and v.shape[0] != batch):
            raise ValueError(f"{path}: the Numba peer takes a scalar or one value per sample, got shape {v.shape}")
        cols.append(np.broadcast_to(v, (batch,)))
    p = np.stack(cols, -1)
    c = lambda i: p[:, i]
    quarter = np.pi * c(DIAM) ** 2 / 4
    b, rl = c(CRIT), c(LAM)
    derived = [
        quarter * 3 / np.tan(c(ALPHA0)) ** 2,
        quarter / np.sin(c(ALPHA0)) ** 2,
        np.cos(c(ALPHA0)) ** 2,
        quarter * c(L0) * c(VSCALE) / np.sin(c(ALPHA0)) ** 2,
        c(COND) * c(RHO0) * np.sqrt(c(TREF) / c(TEMP)),
        np.sqrt(1 - ((rl - b) / (1 - b)) ** 2),
    ]
    return np.ascontiguousarray(np.concatenate([p, np.stack(derived, -1)], -1))


def pack_gains(gains) -> tuple:
    """(scalar gains (12,), (2,)-gains (3, 2)) of a POARCGains shared by the batch."""
    g = np.array([float(np.asarray(getattr(gains, n))) for n in GAINS])
    g2 = np.stack([np.broadcast_to(np.asarray(getattr(gains, n), np.float64), (2,)) for n in GAINS2])
    return g, np.ascontiguousarray(g2)


# ---- kinematics, plant ---------------------------------------------------------------------


def _njit(**options):
    """``numba.njit`` with the machine code cached on disk: the peer takes ~30 s to compile, and a
    second process (the benchmark after the tests, a user's next run) loads it in well under a
    second. Where numba finds no writable place for its cache, it compiles in every process."""

    def wrap(fn):
        try:
            return numba.njit(cache=True, **options)(fn)
        except RuntimeError:  # numba: "cannot cache function …: no locator available"
            return numba.njit(**options)(fn)

    return wrap


_jit = _njit(fastmath=True, error_model="numpy")


@_jit
def _kin(P, tx, ty, wx, wy, l, jac, jdd, second):
    """l (3,), J (3, 2) and, if ``second``, J̇θ̇ (3,) at θ = (tx, ty), θ̇ = (wx, wy); float or complex."""
    cx, sx, cy, sy = np.cos(tx), np.sin(tx), np.cos(ty), np.sin(ty)
    for i in range(3):
        ax, ay, az = P[R_PLAT] * _C[i], P[R_PLAT] * _S[i], -P[OFFSET]
        v0 = cy * ax + sy * az - P[R_BASE] * _C[i]
        v1 = sx * sy * ax + cx * ay - sx * cy * az - P[R_BASE] * _S[i]
        v2 = -cx * sy * ax + sx * ay + cx * cy * az + P[POLE]
        dx1, dx2 = cx * sy * ax - sx * ay - cx * cy * az, sx * sy * ax + cx * ay + sx * cy * az
        dy0, dy1, dy2 = -sy * ax + cy * az, sx * cy * ax + sx * sy * az, -cx * cy * ax - cx * sy * az
        length = np.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
        l[i] = P[L0] - (length - P[FIT])
        jac[i, 0] = -(v1 * dx1 + v2 * dx2) / length
        jac[i, 1] = -(v0 * dy0 + v1 * dy1 + v2 * dy2) / length
        if second:
            dxx1, dxx2 = -sx * sy * ax - cx * ay + sx * cy * az, cx * sy * ax - sx * ay - cx * cy * az
            dxy1, dxy2 = cx * cy * ax + cx * sy * az, sx * cy * ax + sx * sy * az
            dyy0, dyy1, dyy2 = -cy * ax - sy * az, -sx * sy * ax + sx * cy * az, cx * sy * ax - cx * cy * az
            vd0, vd1, vd2 = wy * dy0, wx * dx1 + wy * dy1, wx * dx2 + wy * dy2
            vdd0 = wy * wy * dyy0
            vdd1 = wx * wx * dxx1 + 2 * wx * wy * dxy1 + wy * wy * dyy1
            vdd2 = wx * wx * dxx2 + 2 * wx * wy * dxy2 + wy * wy * dyy2
            vv = v0 * vd0 + v1 * vd1 + v2 * vd2
            ldd = (vd0 * vd0 + vd1 * vd1 + vd2 * vd2 + v0 * vdd0 + v1 * vdd1 + v2 * vdd2) / length - vv * vv / length**3
            jdd[i] = -ldd


@_jit
def _volume(P, l):
    """V and dV/dl of one muscle (float or complex l)."""
    l0, v0, ca2 = P[L0], P[V0], P[CA2]
    eps = l / l0
    s = 1 - eps
    g = s - ca2 * s**3
    gd = -1 + 3 * ca2 * s**2
    kap = P[VCURV]
    return v0 * g * (1 + kap * eps**2) + P[VDEAD], v0 * (gd * (1 + kap * eps**2) + g * 2 * kap * eps) / l0


@_jit
def _area(P, l):
    eps = l / P[L0]
    return P[AREA_A] * (1 - P[KT] * eps) ** 2 - P[AREA_B]


@_jit
def _flow(P, pa, pb):
    """ISO 6358 mass flow a → b (kg/s), laminar branch near r = 1 (as pamjax.pneumatics)."""
    fwd = pa >= pb
    up, dn = (pa, pb) if fwd else (pb, pa)
    r = dn / up
    b, rl = P[CRIT], P[LAM]
    if r <= b:
        psi = 1.0
    elif r < rl:
        psi = math.sqrt(max(1 - ((r - b) / (1 - b)) ** 2, 0.0))
    else:
        psi = P[PSIL] * (1 - r) / (1 - rl)
    q = P[FLOWK] * up * psi
    return q if fwd else -q


@_jit
def _deriv(P, x, oi, oo, dx, l, jac, ldot):
    """dx = f(x) of the plant, x = (θx, θy, θ̇x, θ̇y, p1, p2, p3); leaves J and l̇ in jac, ldot."""
    _kin(P, x[0], x[1], 0.0, 0.0, l, jac, l, False)
    cx, sx, cy, sy = math.cos(x[0]), math.sin(x[0]), math.cos(x[1]), math.sin(x[1])
    l0, patm = P[L0], P[PATM]
    lmax = P[CMAX] * l0
    q0, q1 = -P[DTX], -P[DTY]
    for i in range(3):
        ld = jac[i, 0] * x[2] + jac[i, 1] * x[3]
        ldot[i] = ld
        p = x[4 + i]
        eps = l[i] / l0
        f = _area(P, l[i]) * p + P[C1] * eps + P[C2] * eps**2
        f += P[STOP] * (max(-l[i], 0.0) - max(l[i] - lmax, 0.0))
        f -= (P[FC0] + P[FC1] * max(p, 0.0)) * math.tanh(ld / P[VS]) + P[FV] * ld
        q0 += jac[i, 0] * f
        q1 += jac[i, 1] * f
        vol, dvol = _volume(P, l[i])
        q_in = _flow(P, P[SUPPLY] + patm, p + patm)
        q_out = _flow(P, p + patm, patm)
        charge = P[LCHG] * oi[i] * q_in - P[LEXH] * oo[i] * q_out
        dx[4 + i] = -P[LA] * (p + patm) * dvol * ld / vol + P[RGAS] * P[TEMP] * charge / vol
    m11 = P[IXX] * cy * cy + P[IZZ] * sy * sy
    dm = 2 * sy * cy * (P[IZZ] - P[IXX])
    mg = P[MASS] * P[GRAV]
    g0 = mg * (sx * sy * P[KX] + cx * P[KY] - sx * cy * P[KZ])
    g1 = mg * (-cx * cy * P[KX] - cx * sy * P[KZ])
    dx[0], dx[1] = x[2], x[3]
    dx[2] = (q0 - dm * x[2] * x[3] - g0) / m11
    dx[3] = (q1 + 0.5 * dm * x[2] ** 2 - g1) / P[IYY]


@_jit
def _stiff_part(P, x, jac, ldot, h, a):
    """The friction's velocity Jacobian beyond h|λ| = margin (pamjax.integrators.stiff_part), into a (2, 2)."""
    cy, sy = math.cos(x[1]), math.sin(x[1])
    d00 = d01 = d11 = 0.0
    for i in range(3):
        th = math.tanh(ldot[i] / P[VS])
        slope = (P[FC0] + P[FC1] * max(x[4 + i], 0.0)) / P[VS] * (1 - th * th) + P[FV]
        d00 += slope * jac[i, 0] * jac[i, 0]
        d01 += slope * jac[i, 0] * jac[i, 1]
        d11 += slope * jac[i, 1] * jac[i, 1]
    i0, i1 = 1 / (P[IXX] * cy * cy + P[IZZ] * sy * sy), 1 / P[IYY]
    a00, a01, a10, a11 = -d00 * i0, -d01 * i0, -d01 * i1, -d11 * i1
    tr = -(a00 + a11)
    disc = (0.5 * (a00 - a11)) ** 2 + a01 * a10
    lam = 0.5 * tr + math.sqrt(disc + (1e-3 * tr) ** 2 + 1e-30)
    frac = 1 - min(1.0, RK4_STIFFNESS_MARGIN / (h * lam + 1e-300))
    a[0, 0], a[0, 1], a[1, 0], a[1, 1] = frac * a00, frac * a01, frac * a10, frac * a11


@_jit
def _expm2(m00, m01, m10, m11, e):
    """exp of a 2×2 matrix with real eigenvalues (Cayley–Hamilton, as pamjax.integrators.expm2_real)."""
    s = 0.5 * (m00 + m11)
    z = max((0.5 * (m00 - m11)) ** 2 + m01 * m10, 0.0)
    es = math.exp(s)
    if z < 1e-4:
        ch = es * (1 + z / 2 + z * z / 24 + z**3 / 720)
        shc = es * (1 + z / 6 + z * z / 120 + z**3 / 5040)
    else:
        q = math.sqrt(z)
        up, down = math.exp(s + q), math.exp(s - q)
        ch, shc = 0.5 * (up + down), 0.5 * (up - down) / q
    e[0, 0], e[0, 1] = ch + shc * (m00 - s), shc * m01
    e[1, 0], e[1, 1] = shc * m10, ch + shc * (m11 - s)


@_jit
def _ev(e, v, out):
    """out = (v_θ, E v_θ̇, v_p)."""
    out[:] = v
    out[2] = e[0, 0] * v[2] + e[0, 1] * v[3]
    out[3] = e[1, 0] * v[2] + e[1, 1] * v[3]


@_jit
def _n(P, a, y, oi, oo, k, l, jac, ldot):
    """k = f(y) − (0, A y_θ̇, 0)."""
    _deriv(P, y, oi, oo, k, l, jac, ldot)
    k2, k3 = k[2] - (a[0, 0] * y[2] + a[0, 1] * y[3]), k[3] - (a[1, 0] * y[2] + a[1, 1] * y[3])
    k[2], k[3] = k2, k3


@_jit
def _lawson_step(P, x, h, oi, oo, w):
    """One Lawson–RK4 step of length h in place (pamjax.integrators.lawson_rk4_step); w: workspace."""
    k1, k2, k3, k4, y, ex, e2x, t1, t2 = w.k1, w.k2, w.k3, w.k4, w.y, w.ex, w.e2x, w.t1, w.t2
    l, jac, ldot, a, e = w.l, w.jac, w.ldot, w.a, w.e
    _deriv(P, x, oi, oo, k1, l, jac, ldot)
    _stiff_part(P, x, jac, ldot, h, a)
    _expm2(0.5 * h * a[0, 0], 0.5 * h * a[0, 1], 0.5 * h * a[1, 0], 0.5 * h * a[1, 1], e)
    k1[2], k1[3] = k1[2] - (a[0, 0] * x[2] + a[0, 1] * x[3]), k1[3] - (a[1, 0] * x[2] + a[1, 1] * x[3])
    for j in range(7):
        t1[j] = x[j] + 0.5 * h * k1[j]
    _ev(e, t1, y)
    _n(P, a, y, oi, oo, k2, l, jac, ldot)
    _ev(e, x, ex)
    for j in range(7):
        y[j] = ex[j] + 0.5 * h * k2[j]
    _n(P, a, y, oi, oo, k3, l, jac, ldot)
    _ev(e, ex, e2x)
    _ev(e, k3, t1)
    for j in range(7):
        y[j] = e2x[j] + h * t1[j]
    _n(P, a, y, oi, oo, k4, l, jac, ldot)
    _ev(e, k1, t1)
    _ev(e, t1, t2)  # E E k1
    _ev(e, k2, t1)  # E k2
    _ev(e, k3, y)  # E k3
    for j in range(7):
        x[j] = e2x[j] + h / 6 * (t2[j] + 2 * (t1[j] + y[j]) + k4[j])


@_jit
def _step_period(P, x, u, period, substeps, w):
    """One control period under held u (3,) on the merged grid (pamjax.valve_schedule.segments), in place."""
    t_on = min(max(P[TON], 0.0), period)
    nb = substeps + 5
    bounds = w.bounds
    for i in range(3):
        pulse = abs(u[i]) * period
        end = min(pulse + P[TOFF], period)
        c = max(end, P[TON]) if pulse > P[TON] else P[TON]
        w.close[i] = min(max(c, t_on), period)
        bounds[i] = w.close[i]
        w.inlet[i] = 1.0 if u[i] > 0 else 0.0
    bounds[3] = t_on
    for j in range(substeps + 1):
        bounds[4 + j] = j * (period / substeps)
    bounds.sort()
    for j in range(nb - 1):
        h = bounds[j + 1] - bounds[j]
        if h == 0.0:  # the identity: skipping it changes nothing
            continue
        mid = 0.5 * (bounds[j + 1] + bounds[j])
        for i in range(3):
            op = 1.0 if (mid > t_on and mid < w.close[i]) else 0.0
            w.oi[i], w.oo[i] = op * w.inlet[i], op * (1 - w.inlet[i])
        _lawson_step(P, x, h, w.oi, w.oo, w)


# ---- the POARC (complex-safe model terms) ----------------------------------------------------

X1, X2, NA, FB, GA, GB, GC, AREA = range(8)


@_jit
def _siso(M, tx, ty, wx, wy, chi, t, ha, l, jac, jdd):
    """The SISO model terms of pamjax.controllers.siso into t (8, 3) and H_a (3, 3); complex."""
    _kin(M, tx, ty, wx, wy, l, jac, jdd, True)
    cx, sx, cy, sy = np.cos(tx), np.sin(tx), np.cos(ty), np.sin(ty)
    mi0, mi1 = 1.0 / (M[IXX] * cy**2 + M[IZZ] * sy**2), 1.0 / M[IYY]
    for i in range(3):
        t[X2, i] = jac[i, 0] * wx + jac[i, 1] * wy
        for j in range(3):
            ha[i, j] = jac[i, 0] * mi0 * jac[j, 0] + jac[i, 1] * mi1 * jac[j, 1]
    dm = 2 * sy * cy * (M[IZZ] - M[IXX])
    mg = M[MASS] * M[GRAV]
    b0 = dm * wx * wy + mg * (sx * sy * M[KX] + cx * M[KY] - sx * cy * M[KZ])
    b1 = -0.5 * dm * wx**2 + mg * (-cx * cy * M[KX] - cx * sy * M[KZ])
    for i in range(3):
        b0 += jac[i, 0] * M[FV] * t[X2, i]
        b1 += jac[i, 1] * M[FV] * t[X2, i]
    lam_b = 0.5 * (M[LCHG] + M[LEXH])
    for i in range(3):
        fb = jdd[i] - (jac[i, 0] * mi0 * b0 + jac[i, 1] * mi1 * b1)
        for j in range(3):
            eps = l[j] / M[L0]
            fb += ha[i, j] * (M[C1] * eps + M[C2] * eps**2)
        vol, dvol = _volume(M, l[i])
        t[X1, i] = l[i]
        t[AREA, i] = _area(M, l[i])
        t[NA, i] = ha[i, i] * t[AREA, i]
        t[FB, i] = fb
        t[GA, i] = lam_b * M[RGAS] * M[TEMP] * chi / vol
        t[GB, i] = -M[LA] * dvol / vol
        t[GC, i] = t[GB, i] * M[PATM]


@_jit
def _omega(t, i, x2, k):
    return (t[GB, i] * x2**2 / 2 + k * x2) / t[NA, i], (t[GB, i] * x2 + k) / t[NA, i]


@_jit
def _observer_inputs(M, G, tx, ty, wx, wy, chi, t, eta02, eta1, cw):
    """ζη02 and ζη1 of Eq. (14), with (∂ω/∂x1)·x2 by the complex step (t: the real terms)."""
    k = G[GK]
    _siso(M, tx + 1j * _H * wx, ty + 1j * _H * wy, wx + 0j, wy + 0j, chi, cw.t, cw.ha, cw.l, cw.jac, cw.jdd)
    for i in range(3):
        x2 = t[X2, i]
        held = _omega(cw.t, i, x2, k)[0]
        om, dom = _omega(t, i, x2, k)
        eta02[i] = (-k * om + t[GC, i] * x2 - held.imag / _H - dom * t[FB, i]).real
        eta1[i] = (-dom).real


@_jit
def _virtual(M, G, G2, ref, tt, t, z02, z1_, z2_, b2, rw, vd, z2out, phi2):
    """v_d (3,), z2 (3,) and φ2 (3, 2) of Eqs. (22)–(26) from the model terms t; complex inputs."""
    amp0, amp1, per, off0, off1 = ref[0], ref[1], ref[2], ref[3], ref[4]
    w = 2 * np.pi / per
    s, c = np.sin(w * tt), np.cos(w * tt)
    th0, th1 = off0 + amp0 * s, off1 + amp1 * s
    d0, d1 = amp0 * w * c, amp1 * w * c
    dd0, dd1 = -amp0 * w * w * s, -amp1 * w * w * s
    _kin(M, th0, th1, d0, d1, rw.l, rw.jac, rw.jdd, True)
    k, kc = G[GK], G[GKC]
    for i in range(3):
        om = _omega(t, i, t[X2, i], k)[0]
        ld_dot = rw.jac[i, 0] * d0 + rw.jac[i, 1] * d1
        ld_ddot = rw.jac[i, 0] * dd0 + rw.jac[i, 1] * dd1 + rw.jdd[i]
        z1 = t[X1, i] - rw.l[i]
        e_dot = t[X2, i] - ld_dot
        z2 = e_dot + kc * z1
        na = t[NA, i]
        p0, p1 = na * z1_[i] + 1.0, na * z2_[i]
        phi2[i, 0], phi2[i, 1] = p0, p1
        v_da = -z02[i] - om + (-t[FB, i] + ld_ddot - kc * e_dot - (p0 * b2[i, 0] + p1 * b2[i, 1])) / na
        # |φ2| continued analytically from the real axis, for the complex step
        a0 = p0 if p0.real >= 0 else -p0
        a1 = p1 if p1.real >= 0 else -p1
        h2 = a0 * (G2[2, 0] - G2[1, 0]) + a1 * (G2[2, 1] - G2[1, 1]) + na * G[GZMAX]
        vd[i] = v_da - (G[GK2] + h2**2 / (4 * G[GE2])) * z2 / na
        z2out[i] = z2


@_jit
def _init(M, G, G2, chi, th, s, cw, cw2):
    """Controller state at rest at the measured θ (as NumpyPOARC.init)."""
    k, pref = G[GK], G[GPREF]
    _siso(M, th[0] + 0j, th[1] + 0j, 0j, 0j, chi, cw.t, cw.ha, cw.l, cw.jac, cw.jdd)
    t = cw.t
    for i in range(3):
        om, dom = _omega(t, i, t[X2, i], k)
        prior = 0.0
        for j in range(3):
            if j != i:
                prior += (cw.ha[i, j] * t[AREA, j]).real * pref
        s.beta2[i, 0] = min(max(prior, G2[1, 0]), G2[2, 0])
        s.beta2[i, 1] = min(max(0.0, G2[1, 1]), G2[2, 1])
        s.zeta1[i] = -dom.real / k
        s.zeta2[i] = 1.0 / k
        s.zeta02[i] = pref - om.real - s.zeta1[i] * s.beta2[i, 0] - s.zeta2[i] * s.beta2[i, 1]
        s.zeta01[i] = s.eta01[i] = s.beta3[i] = 0.0
    s.y[:] = th
    s.yd[:] = 0.0
    _observer_inputs(M, G, th[0], th[1], 0.0, 0.0, chi, t, s.eta02, s.eta1, cw2)


@_jit
def _control(M, G, G2, filt, ref, chi, dt, s, t_now, th, cw, cw2, rw, c, u):
    """One POARC step at the measured θ (as NumpyPOARC.step): u (3,) and the state, in place."""
    ad00, ad01, ad10, ad11, bd0, bd1, w = filt[0], filt[1], filt[2], filt[3], filt[4], filt[5], filt[6]
    thd, thdd = c.thd, c.thdd
    for a in range(2):
        ny = ad00 * s.y[a] + ad01 * s.yd[a] + bd0 * th[a]
        nyd = ad10 * s.y[a] + ad11 * s.yd[a] + bd1 * th[a]
        s.y[a], s.yd[a] = ny, nyd
        thd[a], thdd[a] = nyd, w * w * (th[a] - ny) - math.sqrt(2.0) * w * nyd
    k = G[GK]
    ea = math.exp(-k * dt)
    bb = (1 - ea) / k
    for i in range(3):
        s.zeta01[i] = ea * s.zeta01[i] + bb * s.eta01[i]
        s.zeta02[i] = ea * s.zeta02[i] + bb * s.eta02[i]
        s.zeta1[i] = ea * s.zeta1[i] + bb * s.eta1[i]
        s.zeta2[i] = ea * s.zeta2[i] + bb
    _siso(M, th[0] + 0j, th[1] + 0j, thd[0] + 0j, thd[1] + 0j, chi, cw.t, cw.ha, cw.l, cw.jac, cw.jdd)
    t = cw.t
    _observer_inputs(M, G, th[0], th[1], thd[0], thd[1], chi, t, s.eta02, s.eta1, cw2)
    for i in range(3):
        c.z02[i], c.z1[i], c.z2[i] = s.zeta02[i], s.zeta1[i], s.zeta2[i]
        c.b2[i, 0], c.b2[i, 1] = s.beta2[i, 0], s.beta2[i, 1]
    _virtual(M, G, G2, ref, t_now + 0j, t, c.z02, c.z1, c.z2, c.b2, rw, c.vd, c.z2out, c.phi2)
    for i in range(3):
        z2 = c.z2out[i].real
        c.z2real[i] = z2
        for j in range(2):
            old = s.beta2[i, j]
            new = min(max(old + dt * G2[0, j] * c.phi2[i, j].real * z2, G2[1, j]), G2[2, j])
            c.b2[i, j] = old + 1j * _H * ((new - old) / dt)
            s.beta2[i, j] = new
        c.z02[i] = s.zeta02[i] + 1j * _H * (-k * s.zeta02[i] + s.eta02[i])
        c.z1[i] = s.zeta1[i] + 1j * _H * (-k * s.zeta1[i] + s.eta1[i])
        c.z2[i] = s.zeta2[i] + 1j * _H * (-k * s.zeta2[i] + 1.0)
    ih = 1j * _H
    _siso(
        M,
        th[0] + ih * thd[0],
        th[1] + ih * thd[1],
        thd[0] + ih * thdd[0],
        thd[1] + ih * thdd[1],
        chi,
        cw2.t,
        cw2.ha,
        cw2.l,
        cw2.jac,
        cw2.jdd,
    )
    _virtual(M, G, G2, ref, t_now + ih, cw2.t, c.z02, c.z1, c.z2, c.b2, rw, c.vd, c.z2out, c.phi2)
    h3 = (G[GB3MAX] - G[GB3MIN]) + G[GDV]
    for i in range(3):
        z3 = s.zeta01[i] - c.vd[i].real
        na, ga = t[NA, i].real, t[GA, i].real
        u_da = (k * s.zeta01[i] + c.vd[i].imag / _H - na * c.z2real[i] + s.beta3[i]) / ga
        u_ds = -(G[GK3] + h3**2 / (4 * G[GE3])) * z3 / ga
        u[i] = min(max(u_da + u_ds, -1.0), 1.0)
        s.beta3[i] = min(max(s.beta3[i] - dt * G[GG3] * z3, G[GB3MIN]), G[GB3MAX])
        s.eta01[i] = ga * u[i]


@_jit
def _measure(P, th, t, noise, out):
    """Sensed θ: noise, dither, quantization (as pamjax.sensors and the NumPy peer)."""
    for a in range(2):
        x = th[a] + P[NOISE] * noise[a] if P[NOISE] > 0 else th[a]
        if P[DSTART] <= t < P[DSTART] + P[DDUR]:
            x += P[DITH]
        q = P[QUANT]
        out[a] = np.rint(x / q) * q if q > 0 else x


_PlantWork = collections.namedtuple("_PlantWork", "k1 k2 k3 k4 y ex e2x t1 t2 l jac ldot a e bounds close inlet oi oo")
_CWork = collections.namedtuple("_CWork", "t ha l jac jdd")
_CtrlState = collections.namedtuple("_CtrlState", "y yd zeta01 zeta02 zeta1 zeta2 eta01 eta02 eta1 beta2 beta3")
_Scratch = collections.namedtuple("_Scratch", "thd thdd z02 z1 z2 b2 vd z2out phi2 z2real")


@_jit
def _cwork():
    return _CWork(
        np.zeros((8, 3), np.complex128),
        np.zeros((3, 3), np.complex128),
        np.zeros(3, np.complex128),
        np.zeros((3, 2), np.complex128),
        np.zeros(3, np.complex128),
    )


@_jit
def _buffers(substeps):
    v = lambda: np.zeros(7)
    pw = _PlantWork(
        v(),
        v(),
        v(),
        v(),
        v(),
        v(),
        v(),
        v(),
        v(),
        np.zeros(3),
        np.zeros((3, 2)),
        np.zeros(3),
        np.zeros((2, 2)),
        np.zeros((2, 2)),
        np.zeros(substeps + 5),
        np.zeros(3),
        np.zeros(3),
        np.zeros(3),
        np.zeros(3),
    )
    s = _CtrlState(
        np.zeros(2),
        np.zeros(2),
        np.zeros(3),
        np.zeros(3),
        np.zeros(3),
        np.zeros(3),
        np.zeros(3),
        np.zeros(3),
        np.zeros(3),
        np.zeros((3, 2)),
        np.zeros(3),
    )
    z = lambda: np.zeros(3, np.complex128)
    c = _Scratch(
        np.zeros(2),
        np.zeros(2),
        z(),
        z(),
        z(),
        np.zeros((3, 2), np.complex128),
        z(),
        z(),
        np.zeros((3, 2), np.complex128),
        np.zeros(3),
    )
    return pw, s, c


@_njit(parallel=True, error_model="numpy")
def _rollouts(P, M, G, G2, filt, ref, chi, period, substeps, delay, noise, x0, out_theta, out_p, out_u, cost):
    batch, steps = P.shape[0], out_theta.shape[0]
    w_ref = 2 * np.pi / ref[2]
    for b in numba.prange(batch):
        pb = P[b]
        pw, s, c = _buffers(substeps)
        cw, cw2, rw = _cwork(), _cwork(), _cwork()
        x = x0[b].copy()
        buf = np.zeros((delay + 1, 2))
        _measure(pb, x, 0.0, noise[0, b], buf[0])
        for d in range(1, delay + 1):
            buf[d] = buf[0]
        _init(M, G, G2, chi, buf[0], s, cw, cw2)
        u = np.zeros(3)
        acc = 0.0
        for k in range(steps):
            t = k * period
            for d in range(delay):
                buf[d] = buf[d + 1]
            _measure(pb, x, t, noise[k + 1, b], buf[delay])
            _control(M, G, G2, filt, ref, chi, period, s, t, buf[0], cw, cw2, rw, c, u)
            sn = math.sin(w_ref * t)
            for a in range(2):
                out_theta[k, b, a] = x[a]
                acc += (math.degrees(x[a] - (ref[3 + a] + ref[a] * sn))) ** 2
            for i in range(3):
                out_p[k, b, i] = x[4 + i]
                out_u[k, b, i] = u[i]
            _step_period(pb, x, u, period, substeps, pw)
        cost[b] = acc / steps


def rollout(
    gains,
    rig,
    model,
    reference,
    theta0,
    p0,
    steps: int,
    *,
    period: float = 5e-3,
    substeps: int = 8,
    delay: int = 1,
    seed: int = 0,
    threads: int | None = None,
):
    """B closed loops from rest at (θ0 (B, 2), p0 (B, 3)), as :func:`pamjax.numpy_closed_loop.rollout`.

    ``rig``: the plant, its leaves scalars (shared) or (B,) arrays (one rig per sample); ``model``:
    the controller's rig (shared). Returns θ (T, B, 2), p (T, B, 3), u (T, B, 3) and the tracking
    cost per sample (B,) in deg² (as :func:`pamjax.metrics.tracking_cost`). ``threads``: Numba
    threads (default: all cores).
    """
    theta0, p0 = np.atleast_2d(np.asarray(theta0, np.float64)), np.atleast_2d(np.asarray(p0, np.float64))
    batch = theta0.shape[0]
    if p0.shape != (batch, 3):
        raise ValueError(f"p0 must have shape ({batch}, 3), got {p0.shape}")
    ctrl = ncl.NumpyPOARC(gains, model, reference, period)  # the filter, χ and the checks, shared
    P = pack_rigs(rig, batch)
    M = pack_rigs(model, 1)[0]
    G, G2 = pack_gains(gains)
    filt = np.array(
        [ctrl.ad[0, 0], ctrl.ad[0, 1], ctrl.ad[1, 0], ctrl.ad[1, 1], ctrl.bd[0], ctrl.bd[1], float(ctrl.g["bandwidth"])]
    )
    amp, per, off = ctrl.ref
    ref = np.array([*np.broadcast_to(amp, (2,)), per, *np.broadcast_to(off, (2,))], np.float64)
    # the NumPy peer's draws, in its order: the first sample, then one (B, 2) per step
    noise = np.random.default_rng(seed).standard_normal((steps + 1, batch, 2))
    x0 = np.concatenate([theta0, np.zeros((batch, 2)), p0], 1)
    out_theta, out_p, out_u = np.empty((steps, batch, 2)), np.empty((steps, batch, 3)), np.empty((steps, batch, 3))
    cost = np.empty(batch)
    if threads is not None:
        numba.set_num_threads(threads)
    _rollouts(
        P,
        M,
        G,
        G2,
        filt,
        ref,
        float(ctrl.chi),
        float(period),
        int(substeps),
        int(delay),
        noise,
        x0,
        out_theta,
        out_p,
        out_u,
        cost,
    )
    return out_theta, out_p, out_u, cost
