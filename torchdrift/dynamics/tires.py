"""Tire force laws (all batched, differentiable, SI units, angles in rad).

* :func:`simplified_pacejka` — the nominal model's lateral law (paper eqs. 16-17):
  ``F_y = -mu F_z sin(C atan(B alpha))``.
* :func:`magic_formula_lateral` — Pacejka's Magic Formula with curvature factor ``E``:
  ``F_y = -mu D F_z sin(C atan(B alpha - E (B alpha - atan(B alpha))))``; with
  ``D = 1, E = 0`` it is exactly the simplified law.
* ``commonroad_*`` — the Magic Formula 5.2 subset of the CommonRoad vehicle models
  (Althoff & Würsching, "CommonRoad: Vehicle Models", 2020, Sec. on tire models):
  pure and combined longitudinal/lateral slip, no turn slip, all scaling factors 1.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from torchdrift.dynamics.backends import jitable


@jitable
def slip_angles(V, beta, r, delta, a: float, b: float, xp=torch):
    """Front and rear slip angles of the single-track model (paper eq. 17).

    Args:
        V, beta, r: Speed (m/s), body slip (rad), yaw rate (rad/s), each ``[*B]``,
            with ``V cos(beta) > 0``.
        delta: Front steering angle ``[*B]`` in rad.
        a, b: Distances CG-front axle and CG-rear axle in m.
        xp: Math namespace with ``sin, cos, atan`` (``torch``, or ``casadi`` for the
            symbolic baseline).

    Returns:
        ``(alpha_f, alpha_r)``, each ``[*B]`` in rad.
    """
    vx = V * xp.cos(beta)
    vy = V * xp.sin(beta)
    return xp.atan((vy + a * r) / vx) - delta, xp.atan((vy - b * r) / vx)


@jitable
def simplified_pacejka(alpha, F_z, mu, B: float, C: float, xp=torch):
    """Nominal lateral tire force ``-mu F_z sin(C atan(B alpha))`` in N (paper eq. 16)."""
    return -mu * F_z * xp.sin(C * xp.atan(B * alpha))


def magic_formula_lateral(alpha, F_z, mu, B: float, C: float, D: float = 1.0, E: float = 0.0,
                          xp=torch):
    """Magic Formula lateral force in N: ``-mu D F_z sin(C atan(B a - E (B a - atan(B a))))``."""
    Ba = B * alpha
    return -mu * D * F_z * xp.sin(C * xp.atan(Ba - E * (Ba - xp.atan(Ba))))


@dataclass(frozen=True)
class CommonRoadTireParams:
    """CommonRoad MF 5.2 tire coefficients (``parameters_tire.yaml``, from the ADAMS handbook)."""

    p_cx1: float = 1.6411
    p_dx1: float = 1.1739
    p_dx3: float = 0.0
    p_ex1: float = 0.46403
    p_kx1: float = 22.303
    p_hx1: float = 0.0012297
    p_vx1: float = -8.8098e-06
    r_bx1: float = 13.276
    r_bx2: float = -13.778
    r_cx1: float = 1.2568
    r_ex1: float = 0.65225
    r_hx1: float = 0.0050722
    p_cy1: float = 1.3507
    p_dy1: float = 1.0489
    p_dy3: float = -2.8821
    p_ey1: float = -0.0074722
    p_ky1: float = -21.92
    p_hy1: float = 0.0026747
    p_hy3: float = 0.031415
    p_vy1: float = 0.037318
    p_vy3: float = -0.32931
    r_by1: float = 7.1433
    r_by2: float = 9.1916
    r_by3: float = -0.027856
    r_cy1: float = 1.0719
    r_ey1: float = -0.27572
    r_hy1: float = 5.7448e-06
    r_vy1: float = -0.027825
    r_vy3: float = -0.27568
    r_vy4: float = 12.12
    r_vy5: float = 1.9
    r_vy6: float = -10.704


def _mf(B, C, E, s):
    """The Magic Formula core ``sin``-argument: ``C atan(B s - E (B s - atan(B s)))``."""
    Bs = B * s
    return C * torch.atan(Bs - E * (Bs - torch.atan(Bs)))


def commonroad_longitudinal(kappa, gamma: float, F_z, p: CommonRoadTireParams, mu_scale=1.0):
    """Pure-slip longitudinal force in N for longitudinal slip ``kappa`` (CommonRoad sign).

    ``mu_scale`` is MF's friction scaling factor ``lambda_mu_x`` (1 in CommonRoad).
    """
    kappa_x = -kappa + p.p_hx1
    D_x = mu_scale * p.p_dx1 * (1 - p.p_dx3 * gamma**2) * F_z
    B_x = F_z * p.p_kx1 / (p.p_cx1 * D_x)
    return D_x * torch.sin(_mf(B_x, p.p_cx1, p.p_ex1, kappa_x) + F_z * p.p_vx1)


def commonroad_lateral(alpha, gamma: float, F_z, p: CommonRoadTireParams, mu_scale=1.0):
    """Pure-slip lateral force in N and friction ``mu_y`` for slip angle ``alpha`` in rad.

    ``mu_scale`` is MF's friction scaling factor ``lambda_mu_y`` (1 in CommonRoad).
    """
    sign_g = float((gamma > 0) - (gamma < 0))
    S_hy = sign_g * (p.p_hy1 + p.p_hy3 * abs(gamma))
    S_vy = sign_g * F_z * (p.p_vy1 + p.p_vy3 * abs(gamma))
    mu_y = mu_scale * p.p_dy1 * (1 - p.p_dy3 * gamma**2)
    D_y = mu_y * F_z
    B_y = F_z * p.p_ky1 / (p.p_cy1 * D_y)
    return D_y * torch.sin(_mf(B_y, p.p_cy1, p.p_ey1, alpha + S_hy)) + S_vy, mu_y


def commonroad_longitudinal_combined(kappa, alpha, F0_x, p: CommonRoadTireParams):
    """Combined-slip longitudinal force in N from the pure-slip force ``F0_x``."""
    B = p.r_bx1 * torch.cos(torch.atan(p.r_bx2 * kappa))
    S = p.r_hx1
    D = F0_x / torch.cos(_mf(B, p.r_cx1, p.r_ex1, S))
    return D * torch.cos(_mf(B, p.r_cx1, p.r_ex1, alpha + S))


def commonroad_lateral_combined(kappa, alpha, gamma: float, mu_y, F_z, F0_y,
                                p: CommonRoadTireParams):
    """Combined-slip lateral force in N from the pure-slip force ``F0_y``."""
    B = p.r_by1 * torch.cos(torch.atan(p.r_by2 * (alpha - p.r_by3)))
    S = p.r_hy1
    D = F0_y / torch.cos(_mf(B, p.r_cy1, p.r_ey1, S))
    D_v = mu_y * F_z * (p.r_vy1 + p.r_vy3 * gamma) * torch.cos(torch.atan(p.r_vy4 * alpha))
    S_v = D_v * torch.sin(p.r_vy5 * torch.atan(p.r_vy6 * kappa))
    return D * torch.cos(_mf(B, p.r_cy1, p.r_ey1, kappa + S)) + S_v
