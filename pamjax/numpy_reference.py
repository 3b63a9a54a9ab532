"""An independent NumPy float64 reference of the plant derivative, vectorised over a batch.

Written by hand from docs/model.md — closed-form M, C, G and J, no autodiff, no JAX — so that it can
serve as a test oracle for :func:`pamjax.plant.derivative` and as the NumPy peer of the benchmarks.
Parameters are read from a :class:`pamjax.Rig` whose leaves are floats or arrays of shape (B,);
states are arrays with a leading batch axis: theta (B, 2), theta_dot (B, 2), p (B, 3).

With R = Rx(θx)Ry(θy) and ω_b = [cy θ̇x, θ̇y, sy θ̇x]:
  M = diag(Ixx cy² + Izz sy², Iyy);  with m' = ∂M11/∂θy = 2 sy cy (Izz − Ixx):
  C θ̇ = [m' θ̇x θ̇y, −½ m' θ̇x²];  (R c_m)_z = −cx sy c_x + sx c_y + cx cy c_z.
"""

from __future__ import annotations

import numpy as np

ANGLES = np.deg2rad([90.0, 210.0, 330.0])


def _col(x):
    """Parameter as an array broadcastable against a (B, k) state."""
    return np.asarray(x, dtype=np.float64).reshape(-1, 1)


def _rot(theta):
    cx, sx = np.cos(theta[:, 0]), np.sin(theta[:, 0])
    cy, sy = np.cos(theta[:, 1]), np.sin(theta[:, 1])
    z, o = np.zeros_like(cx), np.ones_like(cx)
    rx = np.stack([np.stack([o, z, z], -1), np.stack([z, cx, -sx], -1), np.stack([z, sx, cx], -1)], -2)
    ry = np.stack([np.stack([cy, z, sy], -1), np.stack([z, o, z], -1), np.stack([-sy, z, cy], -1)], -2)
    drx = np.stack([np.stack([z, z, z], -1), np.stack([z, -sx, -cx], -1), np.stack([z, cx, -sx], -1)], -2)
    dry = np.stack([np.stack([-sy, z, cy], -1), np.stack([z, z, z], -1), np.stack([-cy, z, -sy], -1)], -2)
    return rx @ ry, drx @ ry, rx @ dry


def kinematics(theta, rig):
    """l (B, 3) and J (B, 3, 2) in closed form."""
    g, m = rig.geometry, rig.muscle
    theta = np.atleast_2d(theta)
    c, s = np.cos(ANGLES), np.sin(ANGLES)
    rb, rp, d, h = _col(g.r_base), _col(g.r_platform), _col(g.platform_offset), _col(g.pole_height)
    base = np.stack([rb * c, rb * s, np.zeros_like(rb * c)], -1)  # (B, 3, 3)
    plat = np.stack([rp * c, rp * s, -d * np.ones(3)], -1)
    r, drx, dry = _rot(theta)
    centre = np.concatenate([np.zeros_like(h), np.zeros_like(h), h], -1)[:, None, :]
    ra = np.einsum("bjk,bik->bij", r, plat)
    vec = centre + ra - base
    length = np.linalg.norm(vec, axis=-1)
    l = _col(m.rest_length) - (length - _col(g.fitting_length))
    dvx = np.einsum("bjk,bik->bij", drx, plat)
    dvy = np.einsum("bjk,bik->bij", dry, plat)
    jac = -np.stack([np.sum(vec * dvx, -1), np.sum(vec * dvy, -1)], -1) / length[..., None]
    return l, jac


def area(l, m):
    eps = l / _col(m.rest_length)
    a0 = _col(m.alpha0)
    return np.pi * _col(m.diameter) ** 2 / 4 * (3 / np.tan(a0) ** 2 * (1 - _col(m.k) * eps) ** 2 - 1 / np.sin(a0) ** 2)


def force(l, l_dot, p, m, friction_on=True):
    eps = l / _col(m.rest_length)
    f = area(l, m) * p + _col(m.c1) * eps + _col(m.c2) * eps**2
    lmax = _col(m.contraction_max) * _col(m.rest_length)
    f = f + _col(m.stop_stiffness) * (np.maximum(-l, 0) - np.maximum(l - lmax, 0))
    if friction_on:
        coul = _col(m.friction_coulomb) + _col(m.friction_coulomb_per_pa) * np.maximum(p, 0)
        f = f - coul * np.tanh(l_dot / _col(m.friction_vs)) - _col(m.friction_viscous) * l_dot
    return f


def volume(l, m):
    """V (B, 3) and dV/dl (B, 3), analytic."""
    l0 = _col(m.rest_length)
    eps = l / l0
    ca2, sa2 = np.cos(_col(m.alpha0)) ** 2, np.sin(_col(m.alpha0)) ** 2
    v0 = np.pi * _col(m.diameter) ** 2 * l0 / 4 * _col(m.volume_scale) / sa2
    s = 1 - eps
    gfun = s - ca2 * s**3
    gder = -1 + 3 * ca2 * s**2
    kap = _col(m.volume_curvature)
    vol = v0 * gfun * (1 + kap * eps**2) + _col(m.dead_volume)
    dvol = v0 * (gder * (1 + kap * eps**2) + gfun * 2 * kap * eps) / l0
    return vol, dvol


def flow(pa, pb, valve, temperature):
    """ISO 6358 mass flow a → b (kg/s), with the laminar branch near r = 1."""
    fwd = pa >= pb
    up, dn = np.where(fwd, pa, pb), np.where(fwd, pb, pa)
    r = dn / up
    b, rl = _col(valve.critical_ratio), _col(valve.laminar_ratio)
    sub = np.sqrt(np.clip(1 - ((np.clip(r, b, rl) - b) / (1 - b)) ** 2, 0, None))
    psil = np.sqrt(1 - ((rl - b) / (1 - b)) ** 2)
    psi = np.where(r <= b, 1.0, np.where(r < rl, sub, psil * (1 - r) / (1 - rl)))
    q = _col(valve.conductance) * _col(valve.rho0) * up * np.sqrt(_col(valve.t_ref) / _col(temperature)) * psi
    return np.where(fwd, q, -q)


def derivative(rig, theta, theta_dot, p, open_in, open_out, friction_on=True, with_kinematics=False):
    """(θ̇, θ̈, ṗ) of the plant, each with a leading batch axis; with ``with_kinematics`` also
    (J (B, 3, 2), l̇ (B, 3)), which the integrator's friction Jacobian reuses."""
    theta, theta_dot, p = np.atleast_2d(theta), np.atleast_2d(theta_dot), np.atleast_2d(p)
    l, jac = kinematics(theta, rig)
    l_dot = np.einsum("bij,bj->bi", jac, theta_dot)
    f = force(l, l_dot, p, rig.muscle, friction_on)
    bo = rig.body
    ixx, iyy, izz = _col(bo.inertia_xx)[:, 0], _col(bo.inertia_yy)[:, 0], _col(bo.inertia_zz)[:, 0]
    cx, sx = np.cos(theta[:, 0]), np.sin(theta[:, 0])
    cy, sy = np.cos(theta[:, 1]), np.sin(theta[:, 1])
    m11 = ixx * cy**2 + izz * sy**2
    dm = 2 * sy * cy * (izz - ixx)
    cq = np.stack([dm * theta_dot[:, 0] * theta_dot[:, 1], -0.5 * dm * theta_dot[:, 0] ** 2], -1)
    mg = (_col(bo.mass) * _col(bo.gravity))[:, 0]
    kx, ky, kz = _col(bo.com_x)[:, 0], _col(bo.com_y)[:, 0], _col(bo.com_z)[:, 0]
    grav = np.stack([mg * (sx * sy * kx + cx * ky - sx * cy * kz), mg * (-cx * cy * kx - cx * sy * kz)], -1)
    dist = np.concatenate([_col(rig.disturbance.torque_x), _col(rig.disturbance.torque_y)], -1)
    q = np.einsum("bij,bi->bj", jac, f) - dist
    rhs = q - cq - grav
    theta_ddot = np.stack([rhs[:, 0] / m11, rhs[:, 1] / iyy], -1)
    gas = rig.gas
    vol, dvol = volume(l, rig.muscle)
    patm = _col(gas.p_atm)
    q_in = flow(_col(gas.supply) + patm, p + patm, rig.valve, gas.temperature)
    q_out = flow(p + patm, patm + 0 * p, rig.valve, gas.temperature)
    charge = _col(gas.lambda_b_charge) * open_in * q_in - _col(gas.lambda_b_exhaust) * open_out * q_out
    p_dot = -_col(gas.lambda_a) * (p + patm) * dvol * l_dot / vol + _col(gas.gas_constant) * _col(gas.temperature) * charge / vol
    if with_kinematics:
        return (theta_dot, theta_ddot, p_dot), (jac, l_dot)
    return theta_dot, theta_ddot, p_dot
