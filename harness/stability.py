"""Linearised stability boundary of direct force reflection (``[scheme] kind = "direct"``,
docs/schemes.md, issue 12): a discrete-time linear model of the whole loop at the tick
rate, with the exact tick offsets of every link, and its spectral radius against delay.

The model is built from a scenario (its arm, master device, surface, slave gains, observer
poles, operator keys, plant and device RK4 substeps, period, links) at a frozen operating
point (``operating_point``): the human's path at time ``t`` (default its start), the
slave's tip there on the surface, at rest, pressing with lambda* = lambda_sd(t); the
slave's torque tau* = g - J^T n lambda*, its PD target q_sd* = q* + K_ps^-1 tau*, the
master at x_m* = x(q_sd*) (its depth under the surface), the operator's intent still.
Every variable is a deviation from that equilibrium.

Blocks (each an LTI system x' = A x + B u, y = C x + D u per tick; ``LinearNode``):

* master device (``master_block``), state (dq_m [2], v_m [2], I_t, I_f): the device's
  H_m v' = J_m^T F_fb - J_m^T F_hand - D_m v (C qd is quadratic: zero at rest), integrated
  with the code's RK4 over the tick with the inputs held (RK4's polynomial of the linear
  ODE).  The operator's hand force, linearised:
      F_hand = Q J^-T (K_ph J^-1 t_m e_t + K_vh J^-1 t_m de_t + K_ih J^-1 t_m I_t)
               + (k_i I_f + b_h n . J v) n + lambda* / (lambda* + 1 N) Q F_fb
  with t_m the tangent, Q = I - n n^T, e_t = t_m . J dq + delta / (lambda* + 1 N) t_m . F_fb
  the tangential task error (the second term: Q turning with the felt force at the depth
  delta), I_t its integral (the joint error's integral is J^-1 t_m I_t), I_f the force
  integral, I_f' = I_f - dt n . F_fb (the felt force lambda_f = n . F_fb), and the last term
  the push direction n = (F_fb + 1 N Jhat)/|.| turning by Q dF_fb / (lambda* + 1 N) (the
  push is lambda* at rest).  Output: the command (x_m, xd_m) = (J dq, J v).
* slave controller and observer (``slave_block``), state (qhat, q2hat, zhat_1..zhat_p)
  [2 (p + 2)]: the joint PD tau = -K_ps (q - J_sd^-1 x_sd) - K_vs (q2hat - J_sd^-1 xd_sd)
  on the command received, the observer (13)-(17) in its forward-Euler form with (q, tau)
  (N linearised to D q2hat plus the change of H(q)^-1 (tau* - g(q)) with the measured
  pose), and the force fed back: the sensor's (``force = "measured"``, an input) or
  J(q)^-T H(q) zhat_1 of the observer's state at the start of the tick.
* plant (``plant_block``), state (s, sd, F_prev [2]): the arm on the rigid surface, one
  degree of freedom s along the surface (q = q* + t_q s, J t_q the unit tangent: the
  contact is bilateral, so the model holds while lambda > 0), m_t s'' = t_q^T (tau - D t_q
  sd + K t_q s), RK4 over the tick with tau held, K = lambda* d2/dq2 phi(x(q)) - dg/dq
  (the static force turning with the pose); the force sensor's reading F_prev is the
  contact force of the previous tick, lambda = -(c^T H^-1 c)^-1 c^T H^-1 (tau - D q_dot +
  K dq), c = J^T n, times the true normal (which turns with the surface as the tip slides).

Links (``common.nodes``; d each way on the master links):
  plant q[k], F[k] -> slave tick k + d_ps;   slave tau[k] -> plant step k + d_sp;
  master command MC[k] = out(state k) -> slave tick k + d_ms;
  slave feedback FB[k] -> master step k + d_sm.
So a master position at tick k comes back as the force held over the master's step
k + 1 + d_ms + d_sm with the measured force (the sensor reads the previous tick's
force); with the observer's estimate the observer's own lag comes on top.

Left out: the operator's intent moving (the path's speed, lambda_sd's change: the frozen
point), Coriolis terms (quadratic in the speeds), the estimator's Jhat (held; gamma = 10
/s), the part of the push turning with the master's small tangential offset, and every
nonlinearity: contact loss, the protective stop, torque limits.  The blocks agree with
the code's laws to 1e-4 (slave, plant) and 1e-2 (master) in tests/test_stability.py.

``python -m harness.stability`` (or ``teleop study boundary``) prints the spectral radius
per delay at the operating point, the boundary, and the scan along the path.
"""
from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass

import numpy as np

PUSH_BLEND_N = 1.0     # master_proc.schemes.PUSH_BLEND_N (kept in step by a test)
MARGINAL = 1e-9       # |z| up to 1 + MARGINAL counts as stable: an integrator no loop closes sits at 1


# --------------------------------------------------------------------- generic assembly
@dataclass
class LinearNode:
    """A discrete LTI block, per tick: x' = A x + B u, y = C x + D u.  ``inputs`` and
    ``outputs`` name the slices of u and y: {name: size}, in order."""
    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    inputs: dict
    outputs: dict

    def __post_init__(self):
        nx = self.A.shape[0]
        nu, ny = sum(self.inputs.values()), sum(self.outputs.values())
        self.A = np.asarray(self.A, float).reshape(nx, nx)
        self.B = np.asarray(self.B, float).reshape(nx, nu)
        self.C = np.asarray(self.C, float).reshape(ny, nx)
        self.D = np.asarray(self.D, float).reshape(ny, nu)

    @staticmethod
    def _slices(spec):
        out, i = {}, 0
        for k, n in spec.items():
            out[k] = slice(i, i + n)
            i += n
        return out


def close_loop(nodes: dict, links: list, inputs=(), outputs=()):
    """The closed-loop tick map X[k+1] = A X[k] of LTI blocks connected by delay links.

    ``links``: (source node, output, destination node, input, lag L): the destination's
    input at tick k is the source's output of tick k - L (L = 0: the same tick; feedthrough
    D must then leave no algebraic loop).  Every input must be linked once, or be one of
    ``inputs`` ((node, input) pairs left open, in order, forming U).  X holds the nodes'
    states, then for each link its last L outputs (newest first).  Returns (A, layout) with
    layout {node name or link index: slice of X}; with ``inputs`` or ``outputs`` ((node,
    output) pairs forming Y) the system (A, B, C, D, layout) of X' = A X + B U, Y = C X + D U."""
    names = list(nodes)
    layout, n = {}, 0
    for nm in names:
        layout[nm] = slice(n, n + nodes[nm].A.shape[0])
        n += nodes[nm].A.shape[0]
    osl = {nm: LinearNode._slices(nodes[nm].outputs) for nm in names}
    isl = {nm: LinearNode._slices(nodes[nm].inputs) for nm in names}
    seen = set(tuple(io) for io in inputs)
    for i, (src, out, dst, inp, lag) in enumerate(links):
        if (dst, inp) in seen:
            raise ValueError(f"input {dst}.{inp} linked twice")
        seen.add((dst, inp))
        if nodes[src].outputs[out] != nodes[dst].inputs[inp]:
            raise ValueError(f"{src}.{out} -> {dst}.{inp}: sizes differ")
        if lag < 0:
            raise ValueError("lags are >= 0")
        layout[i] = slice(n, n + lag * nodes[src].outputs[out])
        n += lag * nodes[src].outputs[out]
    for nm in names:
        for inp in nodes[nm].inputs:
            if (nm, inp) not in seen:
                raise ValueError(f"input {nm}.{inp} not linked")
    # all outputs of tick k: y = Cx + D u, u = M y + (buffered); solve (I - D M) y = ...
    ysz = {nm: nodes[nm].C.shape[0] for nm in names}
    yoff, m = {}, 0
    for nm in names:
        yoff[nm] = m
        m += ysz[nm]

    Mlin = np.zeros((m, m))           # y -> D u through the lag-0 links
    for src, out, dst, inp, lag in links:
        if lag == 0:
            so, di = osl[src][out], isl[dst][inp]
            Mlin[yoff[dst]: yoff[dst] + ysz[dst], yoff[src] + so.start: yoff[src] + so.stop] += nodes[dst].D[:, di]
    I_M = np.eye(m) - Mlin
    if np.linalg.cond(I_M) > 1e12:
        raise ValueError("algebraic loop through lag-0 links")

    usz = [nodes[nm].inputs[inp] for nm, inp in inputs]
    nu = sum(usz)

    def step(X, U):
        """One tick of every column of (X, U): the closed loop applied to many at once."""
        k = X.shape[1]
        u = {nm: np.zeros((nodes[nm].B.shape[1], k)) for nm in names}
        j = 0
        for (nm, inp), sz in zip(inputs, usz):
            u[nm][isl[nm][inp]] += U[j: j + sz]
            j += sz
        for i, (src, out, dst, inp, lag) in enumerate(links):
            if lag > 0:                   # the output of tick k - lag: the buffer's oldest
                sz = nodes[src].outputs[out]
                u[dst][isl[dst][inp]] += X[layout[i]][(lag - 1) * sz: lag * sz]
        Y0 = np.zeros((m, k))
        for nm in names:
            nd = nodes[nm]
            Y0[yoff[nm]: yoff[nm] + ysz[nm]] = nd.C @ X[layout[nm]] + nd.D @ u[nm]
        Y = np.linalg.solve(I_M, Y0)

        def y_of(src, out):
            so = osl[src][out]
            return Y[yoff[src] + so.start: yoff[src] + so.stop]
        for src, out, dst, inp, lag in links:
            if lag == 0:
                u[dst][isl[dst][inp]] += y_of(src, out)
        Xn = np.zeros_like(X)
        for nm in names:
            nd = nodes[nm]
            Xn[layout[nm]] = nd.A @ X[layout[nm]] + nd.B @ u[nm]
        for i, (src, out, dst, inp, lag) in enumerate(links):
            if lag > 0:
                sz = nodes[src].outputs[out]
                Xn[layout[i]] = np.concatenate([y_of(src, out), X[layout[i]][: (lag - 1) * sz]])
        Yo = np.concatenate([y_of(nm, out) for nm, out in outputs]) if outputs else np.zeros((0, k))
        return Xn, Yo

    A, C = step(np.eye(n), np.zeros((nu, n)))
    if not inputs and not outputs:
        return A, layout
    B, D = step(np.zeros((n, nu)), np.eye(nu))
    return A, B, C, D, layout


def frequency_response(A, B, C, D, f_hz: float, dt: float):
    """C (zI - A)^-1 B + D at z = exp(j 2 pi f dt)."""
    z = np.exp(2j * math.pi * f_hz * dt)
    return C @ np.linalg.solve(z * np.eye(A.shape[0]) - A, B) + D


def spectral_radius(A) -> float:
    return float(np.max(np.abs(np.linalg.eigvals(A)))) if A.size else 0.0


def rk4_map(Ac: np.ndarray, Bc: np.ndarray, dt: float, substeps: int = 1):
    """(Phi, Gamma) of ``substeps`` classical RK4 steps of x' = Ac x + Bc u over dt with u
    held: for a linear ODE each step is x' = P(hA) x + h Q(hA) B u with the degree-4 Taylor
    polynomials P(z) = 1 + z + z^2/2 + z^3/6 + z^4/24, Q(z) = 1 + z/2 + z^2/6 + z^3/24."""
    h = dt / substeps
    n = Ac.shape[0]
    Z = h * Ac
    I = np.eye(n)
    Z2 = Z @ Z
    Z3 = Z2 @ Z
    P = I + Z + Z2 / 2 + Z3 / 6 + Z3 @ Z / 24
    Q = I + Z / 2 + Z2 / 6 + Z3 / 24
    Phi, Gam = I.copy(), np.zeros_like(Bc, dtype=float)
    G1 = h * Q @ Bc
    for _ in range(substeps):
        Phi, Gam = P @ Phi, P @ Gam + G1
    return Phi, Gam


# --------------------------------------------------------------------- operating point
@dataclass
class OperatingPoint:
    q: np.ndarray          # slave joints [rad]: the tip on the surface
    x: np.ndarray          # slave tip [m]
    n: np.ndarray          # outward unit normal at x
    tan: np.ndarray        # unit tangent
    hess: np.ndarray       # surface Hessian at x [1/m]
    lam: float             # static contact force [N]
    t: float               # path time [s]
    tau: np.ndarray        # the slave's static torque, g(q) - J^T n lam [N m]
    q_m: np.ndarray        # master joints [rad] (the slave's PD target q_sd, at its depth)
    x_m: np.ndarray        # master tip [m]

    @property
    def qm(self) -> np.ndarray:
        return self.q_m

    @property
    def depth(self) -> float:
        """The master's depth under the surface along n [m]."""
        return float(-self.n @ (self.x_m - self.x))


def _joint_derivative(fun, q, h: float = 1e-6) -> np.ndarray:
    """d fun / d q (central differences of a smooth function of the joints)."""
    cols = []
    for i in range(len(q)):
        e = np.zeros(len(q))
        e[i] = h
        cols.append((np.asarray(fun(q + e)) - np.asarray(fun(q - e))) / (2 * h))
    return np.array(cols).T


def _gravity(arm, q):
    return np.array(arm.terms2(float(q[0]), float(q[1]), 0.0, 0.0)[3:5])


def operating_point(sc, t: float = 0.0, lam: float | None = None) -> OperatingPoint:
    """The static equilibrium at path time ``t``: the slave's tip at the human's desired
    point (on the surface), at rest, pressing with ``lam`` (default the desired force
    lambda_sd(t)); its torque tau* = g - J^T n lam; the joint PD's target q_sd* = q* +
    K_ps^-1 tau* (exact for the joint PD: tau* has no component along the surface); the
    master at x_m* = x(q_sd*), on the master arm's elbow branch."""
    from common.trajectory import DesiredForce, make_path
    arm = sc.arm.build()
    surf = sc.surface.build()
    x = np.array(make_path(sc.human.path)(t)[0], float)
    elbow = -1 if sc.slave.controller.elbow == "up" else 1
    q = np.array(arm.ik(tuple(x), elbow))
    phi, gx, gy, hxx, hxy, hyy = surf.eval(float(x[0]), float(x[1]))
    n = np.array([gx, gy]) / math.hypot(gx, gy)
    tan = np.array([-n[1], n[0]])
    lam = float(DesiredForce(sc.human.force)(t)) if lam is None else float(lam)
    J = _HJD(arm, q)[1]
    tau = _gravity(arm, q) - J.T @ n * lam
    q_sd = q + tau / np.array(sc.slave.controller.K_ps)
    x_m = np.array(arm.fk(tuple(q_sd)))
    marm = (sc.master.arm or sc.arm).build()
    q_m = np.array(marm.ik(tuple(x_m), -1 if sc.human.elbow == "up" else 1))
    return OperatingPoint(q, x, n, tan, np.array([[hxx, hxy], [hxy, hyy]]), lam, t, tau, q_m, x_m)


def _HJD(arm, q):
    H00, H01, H11, _, _, _, _, J00, J01, J10, J11, _, _ = arm.terms2(float(q[0]), float(q[1]), 0.0, 0.0)
    return (np.array([[H00, H01], [H01, H11]]), np.array([[J00, J01], [J10, J11]]),
            np.diag(arm.d))


# --------------------------------------------------------------------- the blocks
def master_block(sc, op: OperatingPoint) -> LinearNode:
    """The scheme master (device + force operator) along both task directions; input
    F_fb [2] (the force rendered, = F_env received), output cmd = (x_m, xd_m) [4]."""
    if sc.scheme.operator != "force":
        raise ValueError("the model is written for operator = 'force'")
    arm = (sc.master.arm or sc.arm).build()
    dt, s = sc.run.period_s, sc.scheme
    H, J, D = _HJD(arm, op.qm)
    Ji = np.linalg.inv(J)
    n, tm = op.n, op.tan
    Q = np.eye(2) - np.outer(n, n)
    Kp, Kv, Ki = (np.diag(sc.human.K_ph), np.diag(sc.human.K_vh), np.diag(sc.human.K_ih))
    w = Ji @ tm                                   # joint error per m of tangential error
    QJiT = Q @ Ji.T
    turn = op.lam / (op.lam + PUSH_BLEND_N)        # the push turning with the felt force
    # F_hand = Fq dq + Fv v + FI I_t + Ff I_f + FF F_fb
    Fq = QJiT @ Kp @ np.outer(w, tm @ J)
    Fv = QJiT @ Kv @ np.outer(w, tm @ J) + s.hand_damping_ns_m * np.outer(n, n @ J)
    FI = (QJiT @ Ki @ w).reshape(2, 1)
    Ff = (s.human_force_ki_per_s * n).reshape(2, 1)
    FF = turn * Q
    # the tangential error e_t = t . (x_m - x_d) after Q_n turns with the felt force: at
    # depth delta under the surface, d(Q_n (x_m - x_d)) = delta dn, dn = Q dF_fb / (lam* + 1 N)
    beta = op.depth / (op.lam + PUSH_BLEND_N)
    FF = FF + QJiT @ Kp @ np.outer(w, beta * (tm @ Q))
    Hi = np.linalg.inv(H)
    # continuous part over a tick: z = (dq, v), inputs held (F_fb, I_t, I_f)
    Ac = np.zeros((4, 4))
    Ac[0:2, 2:4] = np.eye(2)
    Ac[2:4, 0:2] = -Hi @ J.T @ Fq
    Ac[2:4, 2:4] = -Hi @ (J.T @ Fv + D)
    Bc = np.zeros((4, 4))
    Bc[2:4, 0:2] = Hi @ J.T @ (np.eye(2) - FF)
    Bc[2:4, 2:3] = -Hi @ J.T @ FI
    Bc[2:4, 3:4] = -Hi @ J.T @ Ff
    Phi, Gam = rk4_map(Ac, Bc, dt, sc.master.device_substeps)
    A = np.zeros((6, 6))
    B = np.zeros((6, 2))
    A[0:4, 0:4] = Phi
    A[0:4, 4:6] = Gam[:, 2:4]
    B[0:4, :] = Gam[:, 0:2]
    A[4, 4] = 1.0
    A[4, 0:2] = dt * (tm @ J)                     # I_t += dt e_t (error at the start)
    B[4, :] = dt * beta * (tm @ Q)
    A[5, 5] = 1.0
    B[5, :] = -dt * n                             # I_f += dt (lambda_r - n . F_fb)
    C = np.zeros((4, 6))
    C[0:2, 0:2] = J
    C[2:4, 2:4] = J
    return LinearNode(A, B, C, np.zeros((4, 2)), {"F_fb": 2}, {"cmd": 4})


def slave_block(sc, op: OperatingPoint, force: str, velocity: str = "observer") -> LinearNode:
    """Slave joint PD on the command, the observer (13)-(17), the force fed back.
    Inputs q [2], cmd [4], F_sensor [2], qd [2]; outputs tau [2], FB [2].  ``velocity =
    "true"`` (an experiment, not the code): the PD's damping on the plant's true joint
    velocity (input qd) instead of the observer's q2hat."""
    if sc.scheme.slave_pd != "joint":
        raise ValueError("the model is written for slave_pd = 'joint'")
    arm = sc.arm.build()
    dt = sc.run.period_s
    H, J, D = _HJD(arm, op.q)
    Ji, Hi = np.linalg.inv(J), np.linalg.inv(H)
    Jd = _HJD(arm, op.qm)[1]                      # J(q_sd) of the IK of the command
    Jdi = np.linalg.inv(Jd)
    c = sc.slave.controller
    Kp, Kv = np.diag(c.K_ps), np.diag(c.K_vs)
    lam = sc.slave.observer.lambdas()
    p = len(lam) - 2
    nx = 2 * (p + 2)
    # tau = Tx x + Tu u,  u = (q, x_m, xd_m, F_sensor, qd)
    Tx = np.zeros((2, nx))
    Tu = np.zeros((2, 10))
    if velocity == "observer":
        Tx[:, 2:4] = -Kv
    elif velocity == "true":
        Tu[:, 8:10] = -Kv
    else:
        raise ValueError(f"velocity {velocity!r}: observer or true")
    Tu[:, 0:2] = -Kp
    Tu[:, 2:4] = Kp @ Jdi
    Tu[:, 4:6] = Kv @ Jdi
    # observer, forward Euler: e = q - qhat
    Ao = np.eye(nx)
    Bo = np.zeros((nx, 10))
    E_x = np.zeros((2, nx))
    E_x[:, 0:2] = -np.eye(2)
    E_u = np.zeros((2, 10))
    E_u[:, 0:2] = np.eye(2)
    I2 = np.eye(2)
    # qhat' = qhat + dt (q2hat + lam[p+1] e)
    Ao[0:2, 2:4] += dt * I2
    Ao[0:2] += dt * lam[p + 1] * E_x
    Bo[0:2] += dt * lam[p + 1] * E_u
    # the static torque and disturbance as the measured pose changes: H(q)^-1 (tau* - g(q))
    # in (14), and J(q)^-T H(q) zhat_1* in (18), zhat_1* = -H^-1 (tau* - g) at rest
    z1s = -Hi @ (op.tau - _gravity(arm, op.q))
    Aq = _joint_derivative(lambda qq: np.linalg.solve(_HJD(arm, qq)[0], op.tau - _gravity(arm, qq)), op.q)
    Fq = _joint_derivative(lambda qq: np.linalg.solve(_HJD(arm, qq)[1].T, _HJD(arm, qq)[0] @ z1s), op.q)
    Bo[2:4, 0:2] += dt * Aq
    # q2hat' = q2hat + dt (H^-1 (tau - D q2hat) + z1 + lam[p] e)
    Ao[2:4] += dt * (Hi @ Tx)
    Ao[2:4, 2:4] += -dt * Hi @ D
    Ao[2:4, 4:6] += dt * I2
    Ao[2:4] += dt * lam[p] * E_x
    Bo[2:4] += dt * (Hi @ Tu) + dt * lam[p] * E_u
    for i in range(p):                # z_i' = z_i + dt (z_{i+1} + lam[p-1-i] e); z_p' = z_p + dt lam[0] e
        r = slice(4 + 2 * i, 6 + 2 * i)
        if i < p - 1:
            Ao[r, 6 + 2 * i: 8 + 2 * i] += dt * I2
        Ao[r] += dt * lam[p - 1 - i] * E_x
        Bo[r] += dt * lam[p - 1 - i] * E_u
    C = np.zeros((4, nx))
    Dm = np.zeros((4, 10))
    C[0:2], Dm[0:2] = Tx, Tu
    if force == "measured":
        Dm[2:4, 6:8] = I2
    elif force == "estimated":
        C[2:4, 4:6] = Ji.T @ H                    # (18): J^-T H zhat_1
        Dm[2:4, 0:2] = Fq
    else:
        raise ValueError(f"force {force!r}: measured or estimated")
    return LinearNode(Ao, Bo, C, Dm, {"q": 2, "cmd": 4, "F_sensor": 2, "qd": 2}, {"tau": 2, "FB": 2})


def plant_block(sc, op: OperatingPoint) -> LinearNode:
    """The slave arm on the rigid surface (one tangential degree of freedom), input tau
    [2]; outputs q [2] and the force sensor's reading F [2] (the previous tick's force)."""
    arm = sc.arm.build()
    dt = sc.run.period_s
    H, J, D = _HJD(arm, op.q)
    Hi = np.linalg.inv(H)
    n = op.n
    cvec = J.T @ n
    tq = np.array([-cvec[1], cvec[0]])
    tq = tq / np.linalg.norm(J @ tq)              # J t_q: the unit tangent
    if (J @ tq) @ op.tan < 0:
        tq = -tq
    mt, dtn = tq @ H @ tq, tq @ D @ tq
    # the static force and gravity as the pose changes: the generalised force
    # c(q) lam* - g(q) with c = grad_q phi(x(q)) (its derivative: lam* times the Hessian of
    # phi(x(q)), symmetric), so K = lam* d2psi/dq2 - dg/dq acts on dq = t_q s
    surf = sc.surface.build()

    def c_of(qq):                                  # grad_q phi(x(q)) = J^T grad phi
        xx = arm.fk(tuple(qq))
        return _HJD(arm, qq)[1].T @ np.array(surf.eval(xx[0], xx[1])[1:3])
    Kpsi = _joint_derivative(c_of, op.q)
    Kg = _joint_derivative(lambda qq: _gravity(arm, qq), op.q)
    K = op.lam * 0.5 * (Kpsi + Kpsi.T) - Kg
    Ac = np.array([[0.0, 1.0], [tq @ K @ tq / mt, -dtn / mt]])
    Bc = np.zeros((2, 2))
    Bc[1] = tq / mt
    Phi, Gam = rk4_map(Ac, Bc, dt, sc.plant.substeps)
    # lambda at the start of the tick: -(c^T H^-1 c)^-1 c^T H^-1 (tau - D tq sd)
    g = -(Hi @ cvec) / (cvec @ Hi @ cvec)
    dn = op.hess @ (J @ tq)                        # the true normal turning per m of slide
    A = np.zeros((4, 4))
    B = np.zeros((4, 2))
    A[0:2, 0:2], B[0:2] = Phi, Gam
    # F' = lambda n + lambda* dn s
    A[2:4, 1] = np.outer(n, g) @ (-D @ tq)
    A[2:4, 0] = op.lam * dn + np.outer(n, g) @ (K @ tq)
    B[2:4] = np.outer(n, g)
    C = np.zeros((6, 4))
    C[0:2, 0] = tq
    C[2:4, 2:4] = np.eye(2)
    C[4:6, 1] = tq
    return LinearNode(A, B, C, np.zeros((6, 2)), {"tau": 2}, {"q": 2, "F": 2, "qd": 2})


def delays_of(sc, d: int | None = None) -> dict:
    """The four link delays in ticks: the scenario's, or ``d`` on both master links."""
    L = sc.links
    dms, dsm = (L.master_to_slave, L.slave_to_master) if d is None else (d, d)
    return dict(master_to_slave=dms, slave_to_master=dsm, plant_to_slave=L.plant_to_slave,
                slave_to_plant=L.slave_to_plant)


def direct_loop(sc, d: int | None = None, force: str | None = None, t: float = 0.0,
                op: OperatingPoint | None = None, velocity: str = "observer"):
    """(A, layout) of the direct scheme's closed loop at delay ``d`` each way on the
    master links (None: the scenario's links); ``force``: "measured" or "estimated"
    (default the scenario's); ``velocity``: see ``slave_block``."""
    force = force or sc.scheme.force
    op = op or operating_point(sc, t)
    L = delays_of(sc, d)
    nodes = {"master": master_block(sc, op), "slave": slave_block(sc, op, force, velocity),
             "plant": plant_block(sc, op)}
    links = [("master", "cmd", "slave", "cmd", L["master_to_slave"]),
             ("slave", "FB", "master", "F_fb", L["slave_to_master"]),
             ("slave", "tau", "plant", "tau", L["slave_to_plant"]),
             ("plant", "q", "slave", "q", L["plant_to_slave"]),
             ("plant", "F", "slave", "F_sensor", L["plant_to_slave"]),
             ("plant", "qd", "slave", "qd", L["plant_to_slave"])]
    return close_loop(nodes, links)


def wall_response(sc, f_hz: float, force: str = "measured", t: float = 0.0,
                  velocity: str = "observer", op: OperatingPoint | None = None) -> complex:
    """The slave side's answer to the command along the normal: the force fed back along n
    per metre of commanded depth under the surface (N/m, complex), at ``f_hz``, the
    command's velocity its derivative, from the slave's tick to the feedback it sends
    (the plant's links as in the scenario, no master links).  For a spring-damper k, b_c
    it would be k + j 2 pi f b_c."""
    op = op or operating_point(sc, t)
    L = delays_of(sc, 0)
    nodes = {"slave": slave_block(sc, op, force, velocity), "plant": plant_block(sc, op)}
    links = [("slave", "tau", "plant", "tau", L["slave_to_plant"]),
             ("plant", "q", "slave", "q", L["plant_to_slave"]),
             ("plant", "F", "slave", "F_sensor", L["plant_to_slave"]),
             ("plant", "qd", "slave", "qd", L["plant_to_slave"])]
    A, B, C, D, _ = close_loop(nodes, links, inputs=[("slave", "cmd")], outputs=[("slave", "FB")])
    G = frequency_response(A, B, C, D, f_hz, sc.run.period_s)
    w = 2 * math.pi * f_hz
    u = np.concatenate([-op.n, -1j * w * op.n])    # depth 1 m, its rate
    return complex(op.n @ (G @ u))


def oscillatory_mode(A, dt: float, f_min_hz: float = 1.0) -> tuple[float, float]:
    """(|z|, f [Hz]) of the largest eigenvalue of A whose frequency is above ``f_min_hz``
    (the integrators' slow real modes, near 1 when stable, are left out)."""
    ev = np.linalg.eigvals(A)
    ev = ev[np.abs(np.angle(ev)) > 2.0 * math.pi * f_min_hz * dt]
    if not ev.size:
        return 0.0, 0.0
    i = int(np.argmax(np.abs(ev)))
    return float(abs(ev[i])), float(abs(np.angle(ev[i])) / (2.0 * math.pi * dt))


def spectrum(sc, delays, force: str | None = None, t: float = 0.0, velocity: str = "observer") -> list[dict]:
    """Per delay: the spectral radius ``rho`` of the closed loop, stable when rho <= 1 +
    MARGINAL, and the largest oscillatory mode (``rho_osc``, ``freq_hz``)."""
    op = operating_point(sc, t)
    dt = sc.run.period_s
    rows = []
    for d in delays:
        A, _ = direct_loop(sc, d, force, op=op, velocity=velocity)
        rho = spectral_radius(A)
        ro, f = oscillatory_mode(A, dt)
        rows.append(dict(delay_ticks=int(d), rho=rho, rho_osc=ro, freq_hz=f, stable=bool(rho <= 1.0 + MARGINAL)))
    return rows


def boundary(sc, force: str | None = None, t: float = 0.0, d_max: int = 200,
             velocity: str = "observer") -> int | None:
    """The smallest delay d (ticks each way) with spectral radius above 1 (+ MARGINAL),
    None when every d <= d_max is stable; 0 when even the undelayed loop is unstable."""
    op = operating_point(sc, t)
    for d in range(d_max + 1):
        if spectral_radius(direct_loop(sc, d, force, op=op, velocity=velocity)[0]) > 1.0 + MARGINAL:
            return d
    return None


def path_scan(sc, delays, force: str = "measured", times=None) -> dict:
    """The frozen-time model along the human's path: at each time t of ``times`` (default
    every 0.25 s of the path) the largest oscillatory mode per delay, and per delay the
    accumulated growth: the largest sum of ln rho_osc over consecutive ticks (the
    frozen-time rate held between grid points), as a factor exp(G).  A factor below 1
    means the oscillation decays everywhere; a large one means it grows through some
    stretch of the path even if it decays again later."""
    dt = sc.run.period_s
    if times is None:
        T = sc.human.path.duration_s
        times = [round(i * 0.25, 10) for i in range(int(T / 0.25 + 1e-9) + 1)]
    times = list(times)
    rho = np.zeros((len(times), len(delays)))
    for i, t in enumerate(times):
        op = operating_point(sc, t)
        for j, d in enumerate(delays):
            rho[i, j] = oscillatory_mode(direct_loop(sc, d, force, op=op)[0], dt)[0]
    growth = []
    for j in range(len(delays)):
        lr = np.log(np.maximum(rho[:, j], 1e-300))
        w = np.append(np.diff(times), np.diff(times)[-1:] if len(times) > 1 else [1.0]) / dt
        best = cur = 0.0
        for v in lr * w:                        # largest sum over a run of grid points
            cur = max(0.0, cur + v)
            best = max(best, cur)
        growth.append(float(math.exp(min(best, 700.0))))
    return dict(times=times, delays=list(delays), rho_osc=rho.tolist(), growth=growth)


# --------------------------------------------------------------------- the normal reduction
def normal_parameters(sc, t: float = 0.0) -> dict:
    """The loop's numbers along the normal at the operating point (for the explanation):
    the master's apparent mass and joint friction along n (``master_proc.physical.
    normal_mode``), the hand's damping, and the slave's force per metre and per m/s of
    commanded normal motion against the wall: the PD's torque for a command under the
    surface, projected by the constrained dynamics, lambda = -(c^T H^-1 c)^-1 c^T H^-1 tau
    (the slave does not move along n, so its velocity term adds nothing here), and for
    comparison the joint PD read as a task-space spring, n^T J^-T K_ps J^-1 n."""
    from master_proc.physical import normal_mode
    op = operating_point(sc, t)
    marm = (sc.master.arm or sc.arm).build()
    m_n, d_n = normal_mode(marm, tuple(op.qm), tuple(op.n))
    arm = sc.arm.build()
    H, J, D = _HJD(arm, op.q)
    Hi, Ji = np.linalg.inv(H), np.linalg.inv(J)
    c = J.T @ op.n
    g = -(Hi @ c) / (c @ Hi @ c)
    cc = sc.slave.controller
    into = -op.n                                   # the master under the surface
    return dict(t=t, x=tuple(op.x), n=tuple(op.n), lam=op.lam, m_master_kg=m_n, d_master_ns_m=d_n,
                b_hand_ns_m=sc.scheme.hand_damping_ns_m,
                k_contact_n_m=float(g @ np.diag(cc.K_ps) @ Ji @ into),
                b_contact_ns_m=float(g @ np.diag(cc.K_vs) @ Ji @ into),
                k_task_n_m=float(into @ Ji.T @ np.diag(cc.K_ps) @ Ji @ into))


def normal_loop(m: float, b: float, k: float, b_c: float, lag: int, dt: float = 1e-3,
                substeps: int = 1):
    """(A, layout) of the one-degree-of-freedom reduction: the master a mass ``m`` [kg]
    with damping ``b`` [N s/m] along the normal (depth x, RK4 with the force held), the
    slave against the wall a static map F = k x_cmd + b_c xd_cmd of the command, and the
    whole loop's lag ``lag`` ticks from the master's state to the force held over its step
    (1 + 2 d for the measured force at d ticks each way)."""
    Ac = np.array([[0.0, 1.0], [0.0, -b / m]])
    Bc = np.array([[0.0], [-1.0 / m]])
    Phi, Gam = rk4_map(Ac, Bc, dt, substeps)
    nodes = {"master": LinearNode(Phi, Gam, np.eye(2), np.zeros((2, 1)), {"F": 1}, {"cmd": 2}),
             "wall": LinearNode(np.zeros((0, 0)), np.zeros((0, 2)), np.zeros((1, 0)),
                                np.array([[k, b_c]]), {"cmd": 2}, {"F": 1})}
    return close_loop(nodes, [("master", "cmd", "wall", "cmd", lag), ("wall", "F", "master", "F", 0)])


def observer_lag(sc, f_hz: float) -> tuple[float, float]:
    """The observer's force estimate against the true force at ``f_hz``: (gain, lag in
    ticks: -phase / (2 pi f dt)).  Per joint (gains are scalars times I): the joint a
    double integrator driven by the true disturbance z_1 (held over the tick, exact),
    the observer's forward-Euler update (13)-(17) on its measured q, ẑ_1 at the start of
    the tick as the slave reads it; the known torque cancels."""
    dt = sc.run.period_s
    lam = sc.slave.observer.lambdas()
    p = len(lam) - 2
    n = 2 + p + 2                                  # (q, qd, qhat, q2hat, z_1..z_p)
    A = np.zeros((n, n))
    B = np.zeros(n)
    A[0, 0], A[0, 1], A[1, 1] = 1.0, dt, 1.0
    B[0], B[1] = dt * dt / 2, dt
    e = np.zeros(n)
    e[0], e[2] = 1.0, -1.0                         # q - qhat
    A[2, 2], A[2, 3] = 1.0, dt
    A[2] += dt * lam[p + 1] * e
    A[3, 3], A[3, 4] = 1.0, dt
    A[3] += dt * lam[p] * e
    for i in range(p):
        r = 4 + i
        A[r, r] += 1.0
        if i < p - 1:
            A[r, r + 1] += dt
        A[r] += dt * lam[p - 1 - i] * e
    C = np.zeros(n)
    C[4] = 1.0
    z = np.exp(2j * math.pi * f_hz * dt)
    G = C @ np.linalg.solve(z * np.eye(n) - A, B)
    return float(abs(G)), float(-np.angle(G) / (2 * math.pi * f_hz * dt))


# --------------------------------------------------------------------- command line
DEFAULT_DELAYS = "0,1,2,3,4,5,6,7,8,10,20"
FORCES = ("measured", "estimated")


def direct_scenario(sc):
    """The scenario with ``[scheme] kind = "direct"`` (its other [scheme] keys kept)."""
    import msgspec
    from common import config
    if sc.scheme.kind == "direct":
        return sc
    return config.replace(sc, scheme=msgspec.structs.replace(sc.scheme, kind="direct"))


def analyse(sc, delays, forces=FORCES, t: float = 0.0, path: bool = True) -> dict:
    """Everything ``teleop study boundary`` prints, as a dict (JSON-ready)."""
    sc = direct_scenario(sc)
    out = {"operating_point": {k: (list(map(float, v)) if isinstance(v, tuple) else float(v))
                               for k, v in normal_parameters(sc, t).items()},
           "delays": list(delays), "forces": {}}
    for f in forces:
        r = {"at_operating_point": spectrum(sc, delays, f, t),
             "boundary_ticks": boundary(sc, f, t, max(delays))}
        if path:
            scan = path_scan(sc, delays, f)
            ds = []
            for i, tt in enumerate(scan["times"]):
                first = next((d for d, v in zip(delays, scan["rho_osc"][i]) if v > 1.0 + MARGINAL), None)
                ds.append(first)
            r["path"] = dict(scan, first_unstable_delay=ds)
        out["forces"][f] = r
    return out


def print_analysis(res: dict) -> None:
    o = res["operating_point"]
    print(f"direct force reflection, linearised at t = {o['t']:g} s of the path: x = "
          f"({o['x'][0]:.4f}, {o['x'][1]:.4f}) m, n = ({o['n'][0]:.3f}, {o['n'][1]:.3f})")
    print(f"  master along n: {o['m_master_kg']:.3f} kg, joint friction {o['d_master_ns_m']:.1f} N s/m, "
          f"hand {o['b_hand_ns_m']:g} N s/m; slave against the wall: {o['k_contact_n_m']:.4g} N/m, "
          f"{o['b_contact_ns_m']:.4g} N s/m per commanded depth and speed")
    for f, r in res["forces"].items():
        b = r["boundary_ticks"]
        print(f"force = {f}: spectral radius above 1 from d* = "
              f"{b if b is not None else '> ' + str(max(res['delays']))} ticks each way (at this pose)")
        print(f"  {'d':>4s} {'rho':>9s} {'osc |z|':>9s} {'f [Hz]':>7s}  stable")
        for row in r["at_operating_point"]:
            print(f"  {row['delay_ticks']:4d} {row['rho']:9.6f} {row['rho_osc']:9.6f} {row['freq_hz']:7.1f}  "
                  f"{'yes' if row['stable'] else 'no'}")
        if "path" in r:
            pth = r["path"]
            fu = [d for d in pth["first_unstable_delay"] if d is not None]
            worst = min(fu) if fu else None
            runs, cur = [], None                  # the stretches of the path where d = worst fails
            for t, d in zip(pth["times"], pth["first_unstable_delay"]):
                if d is not None and d == worst:
                    cur = [t, t] if cur is None else [cur[0], t]
                elif cur is not None:
                    runs.append(cur)
                    cur = None
            if cur is not None:
                runs.append(cur)
            where = ", ".join(f"{a:g}" if a == b else f"{a:g}-{b:g}" for a, b in runs)
            print(f"  along the path ({len(pth['times'])} poses, every {pth['times'][1] - pth['times'][0]:g} s): "
                  f"first unstable delay (of those given): {worst if worst is not None else 'none'}"
                  + (f" (at t = {where} s)" if runs else ""))
            print("  growth of the oscillation accumulated along the path (frozen-time rates):")
            print("   " + "  ".join(f"d={d}: x{g:.3g}" for d, g in zip(pth["delays"], pth["growth"])))


def add_arguments(p) -> None:
    p.add_argument("--scenario", default=None, help="scenario (default scenarios/paper.toml)")
    p.add_argument("--delays", default=DEFAULT_DELAYS, help="delays in ticks each way, comma-separated")
    p.add_argument("--force", choices=["estimated", "measured", "both"], default="both")
    p.add_argument("--at", type=float, default=0.0, help="path time of the operating point [s]")
    p.add_argument("--no-path", action="store_true", help="skip the scan along the path")
    p.add_argument("--out", help="write boundary.json into this directory")


def main(args) -> int:
    """``python -m harness.stability`` and ``teleop study boundary`` (which always reports
    both forces: the study's --force has a default)."""
    import json
    from pathlib import Path
    from common import config
    from common.config import DEFAULT_SCENARIO
    g = lambda k, d=None: getattr(args, k, None) if getattr(args, k, None) is not None else d
    sc = config.load(g("scenario", DEFAULT_SCENARIO))
    delays = sorted({int(v) for v in str(g("delays", DEFAULT_DELAYS)).split(",") if v.strip()})
    if not delays or delays[0] < 0:
        raise ValueError("--delays: ticks >= 0, comma-separated")
    f = g("force", "both") if g("what") is None else "both"
    forces = FORCES if f == "both" else (f,)
    res = analyse(sc, delays, forces, float(g("at", 0.0)), path=not g("no_path", False))
    print_analysis(res)
    if g("out"):
        d = Path(g("out"))
        d.mkdir(parents=True, exist_ok=True)
        (d / "boundary.json").write_text(json.dumps(res, indent=1))
        print(f"wrote {d / 'boundary.json'}")
    return 0


if __name__ == "__main__":
    ap = argparse.ArgumentParser(prog="python -m harness.stability", description=__doc__.split("\n\n")[0])
    add_arguments(ap)
    sys.exit(main(ap.parse_args()))
