"""The POARC closed loop in NumPy float64, vectorised over a batch: the benchmarks' NumPy peer.

What a careful NumPy user would write for a Monte Carlo sweep of the same closed loop: one
Python loop over the control periods, every operation vectorised over the B rigs. It is also an
independent check of the JAX rollout (tests/test_bench.py compares the two sample by sample):

* the plant is :func:`pamjax.numpy_reference.derivative` (hand-derived M, C, G, J), integrated
  by the same scheme (RK4 with the friction's excess stiffness as an integrating factor) on
  the same merged grid of uniform steps and valve switching instants;
* the POARC is re-derived here without autodiff: J̇θ̇ in closed form (second directional
  derivative of ‖c + R a_i − b_i‖), and the two directional derivatives the controller needs —
  (∂ω/∂x1)·x2 and v̇_dc of Eq. (28) — by the complex step, f'(x)·v = Im f(x + i h v) / h with
  h = 1e-30, exact to rounding (no cancellation, unlike a finite difference). Everything the
  complex step passes through is analytic except |φ2| in h2, written as z·sign(Re z).

Scope: the POARC with exact valves and saturations (``smooth=False``), a :class:`Sinusoid`
reference, angle quantization, noise (from a NumPy generator, so not the same draws as JAX's
keys) and dither. No divergence freezing: a benchmark peer, not a sweep engine.
"""

from __future__ import annotations

import math

import numpy as np

from . import numpy_reference as npr
from .reference import Sinusoid

_H = 1e-30  # complex step


def _f(x):
    return np.asarray(x, dtype=np.float64)


# ---- kinematics with J̇θ̇, complex-safe -----------------------------------------------------


def _points(geometry):
    c, s = np.cos(npr.ANGLES), np.sin(npr.ANGLES)
    base = np.stack([geometry.r_base * c, geometry.r_base * s, np.zeros(3)], -1)  # (3 muscles, xyz)
    plat = np.stack([geometry.r_platform * c, geometry.r_platform * s, -geometry.platform_offset * np.ones(3)], -1)
    return base, plat


def kinematics2(theta, theta_dot, rig):
    """l, J (…, 3, 2) and J̇θ̇ (…, 3) for postures θ (…, 2) and rates θ̇ (…, 2); complex-safe."""
    g, m = rig.geometry, rig.muscle
    base, plat = _points(g)
    ax, ay, az = plat[:, 0], plat[:, 1], plat[:, 2]
    tx, ty = theta[..., 0:1], theta[..., 1:2]
    cx, sx, cy, sy = np.cos(tx), np.sin(tx), np.cos(ty), np.sin(ty)
    # v = c + R a − b with R = Rx(θx) Ry(θy), and its partial derivatives in θ
    v = np.stack(
        [
            cy * ax + sy * az - base[:, 0],
            sx * sy * ax + cx * ay - sx * cy * az - base[:, 1],
            -cx * sy * ax + sx * ay + cx * cy * az + g.pole_height,
        ],
        -1,
    )
    zero = 0 * cx * ax
    dx = np.stack([zero, cx * sy * ax - sx * ay - cx * cy * az, sx * sy * ax + cx * ay - sx * cy * az], -1)
    dy = np.stack([-sy * ax + cy * az, sx * cy * ax + sx * sy * az, -cx * cy * ax - cx * sy * az], -1)
    dxx = np.stack([zero, -sx * sy * ax - cx * ay + sx * cy * az, cx * sy * ax - sx * ay - cx * cy * az], -1)
    dxy = np.stack([zero, cx * cy * ax + cx * sy * az, sx * cy * ax + sx * sy * az], -1)
    dyy = np.stack([-cy * ax - sy * az, -sx * sy * ax + sx * cy * az, cx * sy * ax - cx * cy * az], -1)
    length = np.sqrt(np.sum(v * v, -1))
    l = m.rest_length - (length - g.fitting_length)
    jac = -np.stack([np.sum(v * dx, -1), np.sum(v * dy, -1)], -1) / length[..., None]
    wx, wy = theta_dot[..., 0:1, None], theta_dot[..., 1:2, None]
    vdot = wx * dx + wy * dy
    vddot = wx * wx * dxx + 2 * wx * wy * dxy + wy * wy * dyy
    vv = np.sum(v * vdot, -1)
    ldd = (np.sum(vdot * vdot, -1) + np.sum(v * vddot, -1)) / length - vv**2 / length**3
    return l, jac, -ldd


def _matvec(a, x):
    return np.sum(a * x[..., None, :], -1)


# ---- the SISO model terms of the controller (pamjax.controllers.siso) ------------------------


def flow_gain(model, p_ref):
    gas = model.gas
    patm = gas.p_atm
    p = _f(p_ref).reshape(1, 1)
    q_in = npr.flow(gas.supply + patm + 0 * p, p + patm, model.valve, gas.temperature)
    q_out = npr.flow(p + patm, patm + 0 * p, model.valve, gas.temperature)
    return float(0.5 * (q_in + q_out)[0, 0])


def siso_terms(model, theta, theta_dot, chi):
    """Dict of (B, 3) arrays: x1, x2, n_a, f_b, g_a, g_b, g_c, plus h_a (B, 3, 3), area (B, 3)."""
    m, body, gas = model.muscle, model.body, model.gas
    l, jac, jdot_qdot = kinematics2(theta, theta_dot, model)
    x2 = _matvec(jac, theta_dot)
    cx, sx = np.cos(theta[:, 0]), np.sin(theta[:, 0])
    cy, sy = np.cos(theta[:, 1]), np.sin(theta[:, 1])
    m_inv = np.stack([1.0 / (body.inertia_xx * cy**2 + body.inertia_zz * sy**2), 1.0 / body.inertia_yy + 0 * cy], -1)
    h_a = np.einsum("bik,bk,bjk->bij", jac, m_inv, jac)
    eps = l / m.rest_length
    area = np.pi * m.diameter**2 / 4 * (3 / math.tan(m.alpha0) ** 2 * (1 - m.k * eps) ** 2 - 1 / math.sin(m.alpha0) ** 2)
    f_r = m.c1 * eps + m.c2 * eps**2
    dm = 2 * sy * cy * (body.inertia_zz - body.inertia_xx)
    wx, wy = theta_dot[:, 0], theta_dot[:, 1]
    mg = body.mass * body.gravity
    kx, ky, kz = body.com_x, body.com_y, body.com_z
    bias = np.stack(
        [dm * wx * wy + mg * (sx * sy * kx + cx * ky - sx * cy * kz), -0.5 * dm * wx**2 + mg * (-cx * cy * kx - cx * sy * kz)], -1
    )
    bias = bias + np.einsum("bij,bi->bj", jac, m.friction_viscous * x2)
    f_b = _matvec(h_a, f_r) + jdot_qdot - _matvec(jac, m_inv * bias)
    vol, dvol = npr.volume(l, m)
    lam_b = 0.5 * (gas.lambda_b_charge + gas.lambda_b_exhaust)
    g_b = -gas.lambda_a * dvol / vol
    return dict(
        x1=l,
        x2=x2,
        n_a=np.diagonal(h_a, axis1=1, axis2=2) * area,
        f_b=f_b,
        g_a=lam_b * gas.gas_constant * gas.temperature * chi / vol,
        g_b=g_b,
        g_c=g_b * gas.p_atm,
        h_a=h_a,
        area=area,
    )


def _omega(t, k):
    return (t["g_b"] * t["x2"] ** 2 / 2 + k * t["x2"]) / t["n_a"], (t["g_b"] * t["x2"] + k) / t["n_a"]


def _cabs(z):
    """|z| continued analytically from the real axis (for the complex step)."""
    return z * np.sign(np.real(z))


# ---- the POARC ------------------------------------------------------------------------------


def _expm(a):
    """Matrix exponential by scaling and squaring of a Taylor series (small dense matrices)."""
    s = max(0, int(np.ceil(np.log2(max(np.abs(a).sum(1).max(), 1e-300)))) + 1)
    a = a / 2**s
    out, term = np.eye(len(a)), np.eye(len(a))
    for j in range(1, 20):
        term = term @ a / j
        out = out + term
    for _ in range(s):
        out = out @ out
    return out


class NumpyPOARC:
    """POARC of :mod:`pamjax.controllers.poarc` on batches; gains and model are shared by the batch."""

    def __init__(self, gains, model, reference, period: float):
        if not isinstance(reference, Sinusoid):
            raise ValueError(f"the NumPy closed loop supports a Sinusoid reference, not {type(reference).__name__}")
        self.g = {f: np.asarray(getattr(gains, f), np.float64) for f in gains.__dataclass_fields__}
        self.model, self.period = model, period
        self.ref = (np.asarray(reference.amplitude, float), float(reference.period), np.asarray(reference.offset, float))
        self.chi = flow_gain(model, self.g["p_ref"])
        w = float(self.g["bandwidth"])
        z = 1.0 / math.sqrt(2.0)
        phi = _expm(np.array([[0.0, 1.0, 0.0], [-w * w, -2 * z * w, w * w], [0.0, 0.0, 0.0]]) * period)
        self.ad, self.bd = phi[:2, :2], phi[:2, 2]

    def _muscle_reference(self, t):
        amp, per, off = self.ref
        w = 2 * np.pi / per
        t = t[:, None]
        th, thd, thdd = off + amp * np.sin(w * t), amp * w * np.cos(w * t), -amp * w * w * np.sin(w * t)
        l, jac, jdot = kinematics2(th, thd, self.model)
        return l, _matvec(jac, thd), _matvec(jac, thdd) + jdot

    def _observer_inputs(self, theta, theta_dot, terms):
        k = self.g["k"]
        x2 = terms["x2"]
        held = siso_terms(self.model, theta + 1j * _H * theta_dot, theta_dot, self.chi)
        held["x2"] = x2
        domega_dx1_x2 = np.imag(_omega(held, k)[0]) / _H
        omega, domega_dx2 = _omega(terms, k)
        eta02 = -k * omega + terms["g_c"] * x2 - domega_dx1_x2 - domega_dx2 * terms["f_b"]
        return eta02, -domega_dx2

    def _virtual(self, theta, theta_dot, zeta02, zeta1, zeta2, beta2, t):
        g = self.g
        terms = siso_terms(self.model, theta, theta_dot, self.chi)
        omega, _ = _omega(terms, g["k"])
        l_d, l_d_dot, l_d_ddot = self._muscle_reference(t)
        z1 = terms["x1"] - l_d
        e_dot = terms["x2"] - l_d_dot
        z2 = e_dot + g["kc"] * z1
        n_a = terms["n_a"]
        phi2 = np.stack([n_a * zeta1 + 1.0, n_a * zeta2], -1)
        v_da = -zeta02 - omega + (-terms["f_b"] + l_d_ddot - g["kc"] * e_dot - np.sum(phi2 * beta2, -1)) / n_a
        h2 = np.sum(_cabs(phi2) * (g["beta2_max"] - g["beta2_min"]), -1) + n_a * g["zeta_err_max"]
        v_ds = -(g["k2"] + h2**2 / (4 * g["eps2"])) * z2 / n_a
        return v_da + v_ds, z2, phi2, terms

    def init(self, theta):
        g = self.g
        b = theta.shape[0]
        terms = siso_terms(self.model, theta, np.zeros_like(theta), self.chi)
        omega, domega_dx2 = _omega(terms, g["k"])
        p_ref = np.full((b, 3), float(g["p_ref"]))
        off = terms["h_a"] * (1 - np.eye(3))
        beta2 = np.stack([_matvec(off, terms["area"] * p_ref), np.zeros((b, 3))], -1)
        beta2 = np.clip(beta2, g["beta2_min"], g["beta2_max"])
        zeta1 = -domega_dx2 / g["k"]
        zeta2 = np.ones((b, 3)) / g["k"]
        zeta02 = p_ref - omega - zeta1 * beta2[..., 0] - zeta2 * beta2[..., 1]
        eta02, eta1 = self._observer_inputs(theta, np.zeros_like(theta), terms)
        zero = np.zeros((b, 3))
        return dict(
            y=theta.copy(),
            y_dot=np.zeros_like(theta),
            zeta01=zero,
            zeta02=zeta02,
            zeta1=zeta1,
            zeta2=zeta2,
            eta01=zero,
            eta02=eta02,
            eta1=eta1,
            beta2=beta2,
            beta3=zero,
        )

    def step(self, s, t, theta):
        g, dt = self.g, self.period
        k = g["k"]
        new_y = self.ad[0, 0] * s["y"] + self.ad[0, 1] * s["y_dot"] + self.bd[0] * theta
        new_yd = self.ad[1, 0] * s["y"] + self.ad[1, 1] * s["y_dot"] + self.bd[1] * theta
        w = g["bandwidth"]
        theta_dot = new_yd
        theta_ddot = w * w * (theta - new_y) - math.sqrt(2.0) * w * new_yd
        a = math.exp(-k * dt)
        bb = (1 - a) / k
        zeta01 = a * s["zeta01"] + bb * s["eta01"]
        zeta02 = a * s["zeta02"] + bb * s["eta02"]
        zeta1 = a * s["zeta1"] + bb * s["eta1"]
        zeta2 = a * s["zeta2"] + bb
        terms = siso_terms(self.model, theta, theta_dot, self.chi)
        eta02, eta1 = self._observer_inputs(theta, theta_dot, terms)
        dz02, dz1, dz2 = -k * zeta02 + eta02, -k * zeta1 + eta1, -k * zeta2 + 1.0
        tt = np.full(theta.shape[0], t)
        _, z2, phi2, terms = self._virtual(theta, theta_dot, zeta02, zeta1, zeta2, s["beta2"], tt)
        beta2 = np.clip(s["beta2"] + dt * g["gamma2"] * phi2 * z2[..., None], g["beta2_min"], g["beta2_max"])
        dbeta2 = (beta2 - s["beta2"]) / dt
        ih = 1j * _H
        vd_c, _, _, _ = self._virtual(
            theta + ih * theta_dot,
            theta_dot + ih * theta_ddot,
            zeta02 + ih * dz02,
            zeta1 + ih * dz1,
            zeta2 + ih * dz2,
            s["beta2"] + ih * dbeta2,
            tt + ih,
        )
        v_d, vdot_dc = np.real(vd_c), np.imag(vd_c) / _H
        z3 = zeta01 - v_d
        h3 = (g["beta3_max"] - g["beta3_min"]) + g["dv_max"]
        n_a, g_a = terms["n_a"], terms["g_a"]
        u_da = (k * zeta01 + vdot_dc - n_a * z2 + s["beta3"]) / g_a
        u_ds = -(g["k3"] + h3**2 / (4 * g["eps3"])) * z3 / g_a
        u = np.clip(u_da + u_ds, -1.0, 1.0)
        beta3 = np.clip(s["beta3"] - dt * g["gamma3"] * z3, g["beta3_min"], g["beta3_max"])
        new = dict(
            y=new_y,
            y_dot=new_yd,
            zeta01=zeta01,
            zeta02=zeta02,
            zeta1=zeta1,
            zeta2=zeta2,
            eta01=g_a * u,
            eta02=eta02,
            eta1=eta1,
            beta2=beta2,
            beta3=beta3,
        )
        return u, new


# ---- plant period and the loop --------------------------------------------------------------


def valve_timing(u, period: float, valve):
    """(t_on, closing times, inlet share) of one PWM period, as :func:`pamjax.pneumatics.valve_timing`."""
    pulse = np.abs(u) * period
    end = np.minimum(pulse + valve.t_off, period)
    t_on = min(max(valve.t_on, 0.0), period)
    close = np.clip(np.where(pulse > valve.t_on, np.maximum(end, valve.t_on), valve.t_on), t_on, period)
    return t_on, close, (u > 0).astype(float)


RK4_STIFFNESS_MARGIN = 2.5  # as pamjax.plant


def _stiff_part(rig, theta, jac, l_dot, p, h):
    """As :func:`pamjax.integrators.stiff_part` of :func:`pamjax.plant.friction_damping`, batched."""
    m, bo = rig.muscle, rig.body
    coulomb = npr._col(m.friction_coulomb) + npr._col(m.friction_coulomb_per_pa) * np.maximum(p, 0.0)
    th = np.tanh(l_dot / npr._col(m.friction_vs))
    slope = coulomb / npr._col(m.friction_vs) * (1 - th * th) + npr._col(m.friction_viscous)
    damping = np.einsum("bi,bij,bik->bjk", slope, jac, jac)
    cy, sy = np.cos(theta[:, 1]), np.sin(theta[:, 1])
    ixx, iyy, izz = (npr._col(v)[:, 0] for v in (bo.inertia_xx, bo.inertia_yy, bo.inertia_zz))
    inv_mass = np.stack([1 / (ixx * cy**2 + izz * sy**2), 1 / iyy + 0 * cy], -1)
    a = -damping * inv_mass[:, :, None]
    tr = -(a[:, 0, 0] + a[:, 1, 1])
    disc = (0.5 * (a[:, 0, 0] - a[:, 1, 1])) ** 2 + a[:, 0, 1] * a[:, 1, 0]
    lam = 0.5 * tr + np.sqrt(disc + (1e-3 * tr) ** 2 + 1e-30)
    frac = 1 - np.minimum(1.0, RK4_STIFFNESS_MARGIN / (h[:, 0] * lam + 1e-300))
    return frac[:, None, None] * a


def _expm2(m):
    """exp of a batch of 2×2 matrices with real eigenvalues (Cayley–Hamilton, as pamjax.integrators.expm2_real)."""
    s = 0.5 * (m[:, 0, 0] + m[:, 1, 1])
    z = np.maximum((0.5 * (m[:, 0, 0] - m[:, 1, 1])) ** 2 + m[:, 0, 1] * m[:, 1, 0], 0.0)
    small = z < 1e-4
    q = np.sqrt(np.where(small, 1.0, z))
    up, down, es = np.exp(s + q), np.exp(s - q), np.exp(s)  # as in JAX: no overflow when very stiff
    ch = np.where(small, es * (1 + z / 2 + z * z / 24 + z**3 / 720), 0.5 * (up + down))
    shc = np.where(small, es * (1 + z / 6 + z * z / 120 + z**3 / 5040), 0.5 * (up - down) / q)
    eye = np.eye(2)[None]
    return ch[:, None, None] * eye + shc[:, None, None] * (m - s[:, None, None] * eye)


def step_period(rig, theta, theta_dot, p, u, period: float, substeps: int, integrator: str = "lawson"):
    """One control period of the plant under held commands u (B, 3) on the merged grid.

    ``integrator``: ``"lawson"`` (RK4 with the friction's excess stiffness as an integrating
    factor, the default of :class:`pamjax.SimConfig`; :func:`pamjax.integrators.lawson_rk4_step`) or
    plain ``"rk4"``.
    """
    b = u.shape[0]
    t_on, close, inlet = valve_timing(u, period, rig.valve)
    grid = np.broadcast_to(np.arange(substeps + 1) * (period / substeps), (b, substeps + 1))
    bounds = np.sort(
        np.concatenate([close, np.full((b, 1), t_on), grid], 1), 1, kind="stable"
    )  # as pamjax.valve_schedule.segments
    mv = lambda a, v: np.einsum("bij,bj->bi", a, v)
    for j in range(bounds.shape[1] - 1):
        h = (bounds[:, j + 1] - bounds[:, j])[:, None]
        mid = 0.5 * (bounds[:, j + 1] + bounds[:, j])[:, None]
        open_ = ((mid > t_on) & (mid < close)).astype(float)
        oi, oo = open_ * inlet, open_ * (1 - inlet)
        d1, (jac, l_dot) = npr.derivative(rig, theta, theta_dot, p, oi, oo, with_kinematics=True)
        a = np.zeros((b, 2, 2)) if integrator == "rk4" else _stiff_part(rig, theta, jac, l_dot, p, h)
        e = _expm2(0.5 * h[:, :, None] * a)
        minus_a = lambda d, thd: (d[0], d[1] - mv(a, thd), d[2])  # N = f − A x on the velocity block
        n = lambda th, thd, pp: minus_a(npr.derivative(rig, th, thd, pp, oi, oo), thd)
        ev = lambda v: (v[0], mv(e, v[1]), v[2])
        axpy = lambda c, k, y: tuple(yi + c * ki for yi, ki in zip(y, k))
        x = (theta, theta_dot, p)
        k1 = minus_a(d1, theta_dot)
        k2 = n(*ev(axpy(h / 2, k1, x)))
        ex = ev(x)
        k3 = n(*axpy(h / 2, k2, ex))
        e2x = ev(ex)
        k4 = n(*axpy(h, ev(k3), e2x))
        inc = tuple(a1 + 2 * (b1 + c1) + d1 for a1, b1, c1, d1 in zip(ev(ev(k1)), ev(k2), ev(k3), k4))
        theta, theta_dot, p = axpy(h / 6, inc, e2x)
    return theta, theta_dot, p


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
    integrator: str = "lawson",
):
    """Run B closed loops from rest at (θ0 (B, 2), p0 (B, 3)); returns θ (T, B, 2), p (T, B, 3), u (T, B, 3).

    ``rig`` is the plant (float leaves, shared by the batch); sample k is taken at t_k = k·T
    before step k, as in :class:`pamjax.Trace`.
    """
    sen = rig.sensors
    rng = np.random.default_rng(seed)
    ctrl = NumpyPOARC(gains, model, reference, period)
    theta, theta_dot, p = _f(theta0).copy(), np.zeros_like(_f(theta0)), _f(p0).copy()

    def measure(th, t):
        x = th + sen.angle_noise * rng.standard_normal(th.shape) if sen.angle_noise > 0 else th.copy()
        if sen.dither_start <= t < sen.dither_start + sen.dither_duration:
            x = x + sen.dither_amplitude
        q = sen.angle_quantum
        return np.round(x / q) * q if q > 0 else x

    sample0 = measure(theta, 0.0)
    buffer = [sample0] * (delay + 1)
    state = ctrl.init(sample0)
    out_theta, out_p, out_u = [], [], []
    for k in range(steps):
        t = k * period
        buffer = buffer[1:] + [measure(theta, t)]
        u, state = ctrl.step(state, t, buffer[0])
        out_theta.append(theta)
        out_p.append(p)
        out_u.append(u)
        theta, theta_dot, p = step_period(rig, theta, theta_dot, p, u, period, substeps, integrator)
    return np.stack(out_theta), np.stack(out_p), np.stack(out_u)


def scipy_rollout(gains, rig, model, reference, theta0, p0, steps: int, *, period: float = 5e-3, rtol: float = 1e-6):
    """The typical user's peer: one rollout, ``scipy.integrate.solve_ivp`` (RK45) between samples.

    Same closed loop as :func:`rollout` with B = 1 and no sensor noise, but the plant is integrated
    by an adaptive solver over each valve-state piece of the period ([0, t_on], then up to each
    closing time, then to T), so the switching is still exact. Needs SciPy (``pip install scipy``).
    Returns θ (T, 2) and the total number of right-hand-side evaluations.
    """
    try:
        from scipy.integrate import solve_ivp
    except ImportError as e:  # pragma: no cover - exercised only without scipy
        raise RuntimeError("the SciPy peer needs scipy: pip install scipy") from e
    v, sen = rig.valve, rig.sensors
    ctrl = NumpyPOARC(gains, model, reference, period)
    x = np.concatenate([_f(theta0).ravel(), np.zeros(2), _f(p0).ravel()])
    q = sen.angle_quantum
    measure = lambda th: (np.round(th / q) * q if q > 0 else th.copy())[None]
    buffer = [measure(x[:2])] * 2
    state = ctrl.init(buffer[0])
    out, nfev = [], 0
    for k in range(steps):
        buffer = buffer[1:] + [measure(x[:2])]
        u, state = ctrl.step(state, k * period, buffer[0])
        u = u[0]
        out.append(x[:2].copy())
        t_on, close, inlet = valve_timing(u, period, v)
        cuts = np.unique(np.concatenate([[0.0, t_on], close, [period]]))
        for a, b in zip(cuts[:-1], cuts[1:]):
            mid = 0.5 * (a + b)
            open_ = ((mid > t_on) & (mid < close)).astype(float)[None]

            def rhs(_, y, oi=open_ * inlet, oo=open_ * (1 - inlet)):
                th, thd, pp = npr.derivative(rig, y[None, :2], y[None, 2:4], y[None, 4:], oi, oo)
                return np.concatenate([th[0], thd[0], pp[0]])

            sol = solve_ivp(rhs, (a, b), x, method="RK45", rtol=rtol, atol=np.r_[1e-9, 1e-9, 1e-7, 1e-7, 1.0, 1.0, 1.0])
            x, nfev = sol.y[:, -1], nfev + sol.nfev
    return np.stack(out), nfev
