"""Typed, frozen scenario configuration loaded from TOML.

A scenario file is decoded straight into the ``msgspec.Struct`` classes below: unknown
keys, wrong types, missing values and out-of-range numbers are rejected at load time with
an error that names the key (``ScenarioError: slave.controller.K_ps: ... - at
`$.slave.controller.K_ps```).  Once loaded the configuration is read-only.  Units are in
the key names.  ``scenarios/paper.toml`` documents every key.
"""
from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import Annotated, Literal

import msgspec

DEFAULT_SCENARIO = Path(__file__).resolve().parent.parent / "scenarios" / "paper.toml"

Pos = Annotated[float, msgspec.Meta(gt=0.0)]
NonNeg = Annotated[float, msgspec.Meta(ge=0.0)]
Ticks = Annotated[int, msgspec.Meta(ge=0, le=100000)]


class ScenarioError(ValueError):
    """A scenario file is malformed; the message names the offending key."""


class _S(msgspec.Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    pass


def _need(cond: bool, key: str, what: str):
    if not cond:
        raise ValueError(f"{key}: {what}")


def _finite(vals, key):
    _need(all(math.isfinite(v) for v in vals), key, "all entries must be finite")


class Run(_S, kw_only=True):
    name: str = "run"
    period_s: Annotated[float, msgspec.Meta(gt=0.0, le=0.1)] = 0.001
    duration_s: Annotated[float, msgspec.Meta(gt=0.0, le=3600.0)] = 10.0
    record_every: Annotated[int, msgspec.Meta(ge=1)] = 1
    flush_ticks: Annotated[int, msgspec.Meta(ge=1, le=100000)] = 100

    def __post_init__(self):
        _need(self.duration_s / self.period_s <= 1e8, "duration_s",
              f"{self.duration_s:g} s at {self.period_s:g} s per tick is more than 1e8 ticks")
        _need(self.duration_s >= self.period_s, "duration_s", "shorter than one period")

    @property
    def ticks(self) -> int:
        return int(round(self.duration_s / self.period_s))


class Arm(_S, kw_only=True):
    """``kind = "planar"``: the hand-written planar arm of ``lengths_m``/``masses_kg``
    (``common.arm``; the 2-link paper arm keeps its fast path), task space (x, y).
    ``kind = "urdf"``: any serial arm from a URDF through Pinocchio (``common.pinarm``),
    from the file ``urdf`` (relative paths: to the working directory, else the repository)
    or the example-robot-data model ``model`` (e.g. "panda"), with the tip point at the
    frame ``tip_frame`` (plus ``tip_offset_m`` in that frame), the joints ``locked_joints``
    held at their rest value, gravity ``gravity_mps2`` along -z of the URDF's world, and
    ``rest_rad`` (one entry per moving joint) the start and null-space posture; task space
    (x, y, z).  ``friction_nms`` (viscous, per joint) in both."""

    kind: Literal["planar", "urdf"] = "planar"
    lengths_m: list[Pos] | None = None
    masses_kg: list[Pos] | None = None
    com_fractions: list[Annotated[float, msgspec.Meta(ge=0.0, le=1.0)]] | None = None
    inertias_kgm2: list[NonNeg] | None = None
    friction_nms: list[NonNeg] | None = None
    gravity_mps2: NonNeg = 0.0
    urdf: str | None = None
    model: str | None = None
    tip_frame: str | None = None
    tip_offset_m: list[float] | None = None
    locked_joints: list[str] = msgspec.field(default_factory=list)
    rest_rad: list[float] | None = None

    def __post_init__(self):
        if self.kind == "planar":
            for k in ("urdf", "model", "tip_frame", "tip_offset_m"):
                _need(getattr(self, k) is None, k, 'only for kind = "urdf"')
            _need(not self.locked_joints, "locked_joints", 'only for kind = "urdf"')
            for k in ("lengths_m", "masses_kg"):
                _need(getattr(self, k) is not None, k, 'missing required field (kind = "planar")')
            n = len(self.lengths_m)
            _need(n >= 1, "lengths_m", "at least one link")
            for k in ("masses_kg", "com_fractions", "inertias_kgm2", "friction_nms", "rest_rad"):
                v = getattr(self, k)
                _need(v is None or len(v) == n, k, f"needs {n} entries (one per link), got {len(v) if v else 0}")
            if self.rest_rad is not None:
                _finite(self.rest_rad, "rest_rad")
            return
        for k in ("lengths_m", "masses_kg", "com_fractions", "inertias_kgm2"):
            _need(getattr(self, k) is None, k, 'only for kind = "planar" (a URDF gives the inertias)')
        _need((self.urdf is None) != (self.model is None), "urdf", "give exactly one of urdf or model")
        _need(self.tip_frame is not None, "tip_frame", 'required for kind = "urdf"')
        _need(self.rest_rad is not None, "rest_rad", 'required for kind = "urdf" (start and null-space posture)')
        _finite(self.rest_rad, "rest_rad")
        if self.tip_offset_m is not None:
            _need(len(self.tip_offset_m) == 3, "tip_offset_m", "needs 3 entries (x, y, z)")
            _finite(self.tip_offset_m, "tip_offset_m")
        arm = self.build()          # loads the URDF: errors name the key
        n = arm.n
        for k in ("friction_nms", "rest_rad"):
            v = getattr(self, k)
            _need(v is None or len(v) == n, k,
                  f"needs {n} entries (one per moving joint of the model), got {len(v or ())}")

    @property
    def n(self) -> int:
        return len(self.lengths_m) if self.kind == "planar" else len(self.rest_rad)

    @property
    def dim(self) -> int:
        """Task-space dimension: 2 for planar arms, 3 for URDF arms."""
        return 2 if self.kind == "planar" else 3

    def build(self):
        if self.kind == "planar":
            from .arm import PlanarArm
            return PlanarArm(self.lengths_m, self.masses_kg, self.com_fractions, self.inertias_kgm2,
                             self.friction_nms, self.gravity_mps2)
        from .pinarm import load_urdf_arm
        return load_urdf_arm(urdf=self.urdf, model=self.model, tip_frame=self.tip_frame,
                             tip_offset=tuple(self.tip_offset_m or (0.0, 0.0, 0.0)),
                             locked=tuple(self.locked_joints),
                             friction=tuple(self.friction_nms) if self.friction_nms else None,
                             gravity=self.gravity_mps2)

    def rest(self) -> tuple[float, ...]:
        return tuple(self.rest_rad) if self.rest_rad is not None else (0.0,) * self.n


class Surface(_S, kw_only=True):
    """``kind`` = circle (center_m, radius_m, side), ellipse (center_m, semi_axes_m, side)
    and plane (point_m, normal) in the plane of a planar arm (2 entries each); plane,
    sphere (center_m, radius_m, side) and cylinder (center_m: a point of the axis, axis,
    radius_m, side) in the 3-D task space of a URDF arm (3 entries each)."""

    kind: Literal["circle", "plane", "ellipse", "sphere", "cylinder"] = "circle"
    center_m: list[float] | None = None
    radius_m: Pos | None = None
    semi_axes_m: list[Pos] | None = None
    point_m: list[float] | None = None
    normal: list[float] | None = None
    axis: list[float] | None = None
    side: Literal["outside", "inside"] = "outside"

    def __post_init__(self):
        req = {"circle": ("center_m", "radius_m"), "plane": ("point_m", "normal"),
               "ellipse": ("center_m", "semi_axes_m"), "sphere": ("center_m", "radius_m"),
               "cylinder": ("center_m", "axis", "radius_m")}[self.kind]
        for k in req:
            _need(getattr(self, k) is not None, k, f"required for kind = {self.kind!r}")
        used = set(req) | {"side"}
        for k in ("center_m", "radius_m", "semi_axes_m", "point_m", "normal", "axis"):
            _need(k in used or getattr(self, k) is None, k, f"not used by kind = {self.kind!r}")
        dim = self.dim
        for k in ("center_m", "point_m", "normal", "semi_axes_m", "axis"):
            v = getattr(self, k)
            if v is not None:
                _need(len(v) == dim, k, f"needs {dim} entries ({', '.join('xyz'[:dim])})"
                      + (" (a plane has 2 in a planar task space, 3 in a spatial one)"
                         if self.kind == "plane" else ""))
                _finite(v, k)
        for k in ("normal", "axis"):
            v = getattr(self, k)
            if v is not None:
                _need(math.hypot(*v) > 0, k, "must be non-zero")

    @property
    def dim(self) -> int:
        """Task-space dimension of the shape: 2 (circle, ellipse, 2-entry plane) or 3."""
        if self.kind in ("sphere", "cylinder"):
            return 3
        if self.kind == "plane":
            return len(self.point_m) if len(self.point_m) in (2, 3) else 2
        return 2

    def build(self):
        from .surface import make_surface
        if self.kind == "circle":
            return make_surface("circle", center_m=self.center_m, radius_m=self.radius_m, side=self.side)
        if self.kind == "plane":
            return make_surface("plane" if self.dim == 2 else "plane3", point_m=self.point_m, normal=self.normal)
        if self.kind == "sphere":
            return make_surface("sphere", center_m=self.center_m, radius_m=self.radius_m, side=self.side)
        if self.kind == "cylinder":
            return make_surface("cylinder", center_m=self.center_m, axis=self.axis,
                                radius_m=self.radius_m, side=self.side)
        return make_surface("ellipse", center_m=self.center_m, semi_axes_m=self.semi_axes_m, side=self.side)


class Plant(_S, kw_only=True):
    """``engine = "builtin"``: the rigid-constraint integrator (``plant_proc.plant``);
    ``"mujoco"``: MuJoCo's soft contact (``plant_proc.mujoco_plant``, docs/plants.md; planar
    and URDF arms) with
    ``contact_timeconst_s``, ``contact_dampratio`` (MuJoCo's solref) and the tip sphere's
    ``tip_radius_m``; substeps, Baumgarte, projection and release are the built-in's."""

    engine: Literal["builtin", "mujoco"] = "builtin"
    contact_timeconst_s: Pos | None = None
    contact_dampratio: Pos | None = None
    tip_radius_m: Pos | None = None
    substeps: Annotated[int, msgspec.Meta(ge=1, le=1000)] = 1
    baumgarte_alpha_per_s: NonNeg = 0.0
    baumgarte_beta_per_s: NonNeg = 0.0
    project: bool = True
    encoder_counts_per_rev: Annotated[int, msgspec.Meta(ge=0)] = 0
    release_threshold_n: NonNeg = 0.0

    def __post_init__(self):
        mj = self.engine == "mujoco"
        defaults = {"contact_timeconst_s": 0.002, "contact_dampratio": 1.0, "tip_radius_m": 0.001}
        for k, v in defaults.items():
            if getattr(self, k) is None:
                if mj:
                    object.__setattr__(self, k, v)
            else:
                _need(mj, k, 'only for engine = "mujoco"')
        if mj:
            for k, default in (("substeps", 1), ("baumgarte_alpha_per_s", 0.0),
                               ("baumgarte_beta_per_s", 0.0), ("release_threshold_n", 0.0)):
                _need(getattr(self, k) == default, k, 'only for engine = "builtin"')


class Observer(_S, kw_only=True):
    """Extended-state high-gain (GPI) observer (13)-(17): ``p`` integrators in the
    disturbance model and either ``poles`` (p+2 negative reals) or ``gains``
    (lambda_0 .. lambda_{p+1})."""

    p: Annotated[int, msgspec.Meta(ge=1, le=6)] = 2
    poles: list[float] | None = None
    gains: list[Pos] | None = None

    def __post_init__(self):
        _need((self.poles is None) != (self.gains is None), "poles",
              "give exactly one of poles or gains")
        v = self.poles if self.poles is not None else self.gains
        k = "poles" if self.poles is not None else "gains"
        _need(len(v) == self.p + 2, k, f"needs p + 2 = {self.p + 2} entries, got {len(v)}")
        _finite(v, k)
        if self.poles is not None:
            _need(all(x < 0 for x in self.poles), "poles", "must all be negative (stable)")

    def lambdas(self) -> tuple[float, ...]:
        """(lambda_0, ..., lambda_{p+1}) of the characteristic polynomial
        s^{p+2} + lambda_{p+1} s^{p+1} + ... + lambda_0."""
        if self.gains is not None:
            return tuple(float(g) for g in self.gains)
        c = [1.0]                                   # coefficients, highest power first
        for pole in self.poles:
            c = [a - pole * b for a, b in zip(c + [0.0], [0.0] + c)]
        return tuple(reversed(c[1:]))


class Estimator(_S, kw_only=True):
    gamma: Pos = 10.0
    epsilon_n: Pos = 1e-4
    initial_gradient: list[float]

    def __post_init__(self):
        _need(len(self.initial_gradient) in (2, 3), "initial_gradient",
              "needs 2 entries (planar arm) or 3 (URDF arm)")
        _finite(self.initial_gradient, "initial_gradient")
        _need(abs(math.hypot(*self.initial_gradient) - 1.0) < 1e-9, "initial_gradient",
              "must be a unit vector (the estimator keeps its norm, (20))")


class SlaveController(_S, kw_only=True):
    K_ps: list[Pos]
    K_vs: list[Pos]
    K_is: list[NonNeg]
    k_Fis: NonNeg
    elbow: Literal["up", "down"] = "up"
    gravity_compensation: bool = False      # add g(q) to (23) (what a torque-controlled arm's drives do)
    null_space_gain: Annotated[float, msgspec.Meta(ge=0.0, le=1.0)] = 0.002   # n-joint IK, per tick (docs/model.md)


class Slave(_S, kw_only=True):
    observer: Observer
    estimator: Estimator
    controller: SlaveController


class Master(_S, kw_only=True):
    """``kind = "ideal"``: the closed loop (62) of a dynamically cancelled master pinned to
    its virtual surface (docs/model.md).  ``kind = "literal"`` and ``"physical"``: a device
    with its own dynamics (1) driven by the human (34), lambda_v from (30), the master
    torque (31) from measured positions and velocities only (docs/master.md); on arms other
    than the 2-link paper arm the device is the slave arm's own model (docs/master.md §7).

    Variant keys (literal/physical only; unset: the kind's default):
    ``update`` of (30) per tick: "explicit" (``iterations`` steps on the estimated
    acceleration; literal), "iterated" (``iterations`` steps on the device model's predicted
    acceleration), "implicit" (their fixed point; physical); ``inertia_compensation`` c_H in
    tau_m = ... + c_H H_m a_hat (1: (31) with the estimated acceleration; literal);
    ``human_normal_damping_ns_m`` (hand damping along the normal, default 0);
    ``accel_filter_hz`` (low-pass of the acceleration estimate, 0: none);
    ``device_substeps`` (RK4 steps per tick of (1)).  ``arm`` is the device (default: the
    slave arm for ideal/literal, a light haptic device for physical)."""

    kind: Literal["ideal", "literal", "physical"] = "ideal"
    k_Fv: NonNeg
    k_Fiv: NonNeg
    eta_per_s: Pos = 500.0
    alpha_v: Pos = 1.0
    xi: Pos = 0.1
    omega_n_rad_s: Pos = 200.0
    arm: Arm | None = None
    update: Literal["explicit", "iterated", "implicit"] | None = None
    iterations: Annotated[int, msgspec.Meta(ge=1, le=1000)] | None = None
    inertia_compensation: Annotated[float, msgspec.Meta(ge=0.0, le=1.0)] | None = None
    human_normal_damping_ns_m: NonNeg = 0.0
    accel_filter_hz: NonNeg = 0.0
    device_substeps: Annotated[int, msgspec.Meta(ge=1, le=100)] = 1

    def __post_init__(self):
        if self.kind == "ideal":
            for k, default in (("update", None), ("iterations", None), ("inertia_compensation", None),
                               ("human_normal_damping_ns_m", 0.0), ("accel_filter_hz", 0.0),
                               ("device_substeps", 1)):
                _need(getattr(self, k) == default, k,
                      'only for kind = "literal" or "physical" (the ideal master has no device dynamics)')
        for k in ("human_normal_damping_ns_m", "accel_filter_hz"):
            _finite([getattr(self, k)], k)
        update = self.update or {"literal": "explicit", "physical": "implicit"}.get(self.kind)
        if update == "implicit":
            _need(self.k_Fv > 0.0, "k_Fv", "the implicit update of (30) needs k_Fv > 0 (lambda_v acts through it)")
            _need(self.iterations is None, "iterations",
                  'not used by update = "implicit" (the fixed point of the iteration)')


class HumanPath(_S, kw_only=True):
    kind: Literal["arc", "line"] = "arc"
    start_m: list[float]
    end_m: list[float]
    center_m: list[float] | None = None
    duration_s: Pos = 10.0
    arc: Literal["short", "long"] = "short"

    def __post_init__(self):
        dim = len(self.start_m)
        for k in ("start_m", "end_m"):
            _need(len(getattr(self, k)) in (2, 3), k, "needs 2 entries (x, y) or 3 (x, y, z)")
            _need(len(getattr(self, k)) == dim, k, f"needs {dim} entries, as start_m")
            _finite(getattr(self, k), k)
        if self.kind == "arc":
            _need(dim == 2, "kind", 'an arc is planar: use kind = "line" in 3-D')
            _need(self.center_m is not None and len(self.center_m) == 2, "center_m",
                  "an arc needs center_m = [x, y]")
            r0 = math.dist(self.start_m, self.center_m)
            r1 = math.dist(self.end_m, self.center_m)
            _need(r0 > 0 and abs(r0 - r1) < 1e-9 * max(1.0, r0), "end_m",
                  f"start and end must be equidistant from center_m ({r0:.6g} m vs {r1:.6g} m)")


class Force(_S, kw_only=True):
    """Desired contact force: ``paper`` is (87), lambda_sd = base + amplitude
    cos(0.8 pi t/t_f) sin(1.6 pi t/t_f), held after t_f; ``constant`` is base;
    ``multisine`` (a small excitation for frequency responses, ``teleop study
    transparency``): base until ``start_s``, then base + (amplitude / n) sum_i sin(2 pi f_i
    (t - start_s) + phi_i) with the n = ``n_freqs`` frequencies f_i = m_i ``f_min_hz``
    (integers m_i log-spaced from 1 to ``f_max_hz / f_min_hz``: the signal repeats every
    1 / f_min_hz) and Schroeder's phases phi_i = -pi i (i - 1) / n."""

    kind: Literal["paper", "constant", "multisine"] = "paper"
    base_n: NonNeg = 20.0
    amplitude_n: float = 40.0
    t_f_s: Pos = 10.0
    f_min_hz: Pos = 0.5
    f_max_hz: Pos = 50.0
    n_freqs: Annotated[int, msgspec.Meta(ge=1, le=200)] = 12
    start_s: NonNeg = 2.0

    def __post_init__(self):
        if self.kind == "multisine":
            _need(self.f_max_hz > self.f_min_hz, "f_max_hz",
                  f"must be above f_min_hz ({self.f_max_hz} <= {self.f_min_hz})")
            _need(self.f_max_hz <= 250.0, "f_max_hz", "at most 250 Hz (a quarter of the 1 kHz tick rate)")
            _need(abs(self.amplitude_n) <= self.base_n, "amplitude_n",
                  "a multisine's amplitude at most base_n (the operator never pulls)")


class Human(_S, kw_only=True):
    K_ph: list[NonNeg]
    K_vh: list[Pos]
    K_ih: list[NonNeg]
    k_Fh: NonNeg
    k_Fih: NonNeg
    elbow: Literal["up", "down"] = "up"
    null_space_gain: Annotated[float, msgspec.Meta(ge=0.0, le=1.0)] = 0.002   # n-joint IK of q_d, per tick
    path: HumanPath
    force: Force = Force()


class Links(_S, kw_only=True):
    """Delay of each link in ticks (0: the message of the same tick)."""

    plant_to_slave: Ticks = 0
    slave_to_plant: Ticks = 0
    master_to_slave: Ticks = 0
    slave_to_master: Ticks = 0


class Jitter(_S, kw_only=True):
    """Random extra delay per message: none, uniform on [0, max_s], exponential with mean
    mean_s, or normal (mean_s, std_s) truncated at 0; rounded up to whole ticks."""

    kind: Literal["none", "uniform", "exponential", "normal"] = "none"
    max_s: NonNeg = 0.0
    mean_s: NonNeg = 0.0
    std_s: NonNeg = 0.0


class Loss(_S, kw_only=True):
    """none; bernoulli with probability p; gilbert_elliott: a good and a bad state with
    transition probabilities per message and a loss probability in each state; window:
    every message stamped in [from_tick, to_tick) (fault injection)."""

    kind: Literal["none", "bernoulli", "gilbert_elliott", "window"] = "none"
    p: Annotated[float, msgspec.Meta(ge=0.0, le=1.0)] = 0.0
    from_tick: Annotated[int, msgspec.Meta(ge=0)] = 0     # window: every message stamped
    to_tick: Annotated[int, msgspec.Meta(ge=0)] = 0       # from_tick <= s < to_tick is lost
    p_good_to_bad: Annotated[float, msgspec.Meta(ge=0.0, le=1.0)] = 0.0
    p_bad_to_good: Annotated[float, msgspec.Meta(ge=0.0, le=1.0)] = 1.0
    loss_good: Annotated[float, msgspec.Meta(ge=0.0, le=1.0)] = 0.0
    loss_bad: Annotated[float, msgspec.Meta(ge=0.0, le=1.0)] = 1.0


class Channel(_S, kw_only=True):
    """Emulated channel of one link (on top of its [links] delay); seeded, deterministic."""

    seed: Annotated[int, msgspec.Meta(ge=0)] = 1
    jitter: Jitter = Jitter()
    loss: Loss = Loss()
    duplicate_p: Annotated[float, msgspec.Meta(ge=0.0, le=1.0)] = 0.0
    reorder: bool = True

    def active(self) -> bool:
        return self.jitter.kind != "none" or self.loss.kind != "none" or self.duplicate_p > 0


class Channels(_S, kw_only=True):
    plant_to_slave: Channel = Channel()
    slave_to_plant: Channel = Channel()
    master_to_slave: Channel = Channel()
    slave_to_master: Channel = Channel()


class Safety(_S, kw_only=True):
    """Watchdogs and limits (docs/faults.md).  Timeouts count ticks without a new message
    on the link (its age in ticks); 0 disables a watchdog."""

    plant_command_timeout_ticks: Ticks = 20        # libfranka stops after 20 missed commands
    plant_brake_damping_nms: NonNeg = 5.0           # safe state: tau = -B qd, for the rest of the run
    slave_master_timeout_ticks: Ticks = 100        # hold the pose, ramp lambda_sd to zero
    slave_force_ramp_s: Pos = 0.5
    slave_state_timeout_ticks: Ticks = 10          # no joint state: stop commanding
    master_feedback_timeout_ticks: Ticks = 100     # no feedback: stop rendering force
    tau_max_nm: list[Pos] = msgspec.field(default_factory=lambda: [50.0, 50.0])   # joint torque limit
    contact_force_max_n: Pos = 150.0               # protective stop above this lambda_hat
    speed_max_rad_s: Pos = 3.0                     # protective stop above this |q2hat|


class Can(_S, kw_only=True):
    """CAN joint I/O (docs/can.md), used when a process runs with --joint-io can.
    counts_per_rev = 0: the plant's encoder_counts_per_rev, or 2^19 when that is 0 too."""

    counts_per_rev: Annotated[int, msgspec.Meta(ge=0)] = 0
    torque_lsb_nm: Pos = 1e-3
    torque_max_nm: Pos = 100.0
    q_max_rad: Pos = 1000.0
    bitrate_bps: Annotated[int, msgspec.Meta(ge=10_000, le=8_000_000)] = 1_000_000
    emulate_frame_time: bool = False
    heartbeat_s: Pos = 0.02


class Scheme(_S, kw_only=True):
    """The bilateral architecture (docs/schemes.md).  ``kind = "paper"``: the paper's scheme
    (sections [slave], [master]; every other key here must keep its default).  The others
    run on the physical master's device (``master.arm`` or its default haptic device) with a
    slave position controller, the same arm, surface, human and links:
    ``direct`` (position-force: x_sd = x_m, the master renders the slave's force),
    ``wave`` (wave variables, impedance ``wave_impedance_ns_m``), ``tdpa`` (direct with the
    time-domain passivity observer/controller at both ports).

    ``force``: the force fed back, the observer's estimate (18) ("estimated", no sensor) or
    the plant's true contact force ("measured", a force sensor on the link
    ``force_sensor``).  ``slave_pd``: "task" (F = kp (x_sd - x_s) + kd (xd_sd - xd_s_hat),
    tau = J^T F) or "joint" (slave.controller.K_ps, K_vs on q_sd = IK(x_sd)).
    The operator: the human's tangential PID (34) and a force source pushing along the
    estimated normal, f_push = lambda_sd + ``human_force_ki_per_s`` int (lambda_sd - lambda_felt),
    with hand damping ``hand_damping_ns_m`` along the normal; the operator leans in over the
    first ``human_force_ramp_s`` (lambda_sd scaled by min(1, t / ramp) in both terms).
    ``operator = "impedance"``: the passive variant, the hand along the normal a spring
    ``hand_stiffness_n_m`` preloaded to push lambda_sd at the desired point, and the damper
    (no force integral)."""

    kind: Literal["paper", "direct", "wave", "tdpa"] = "paper"
    force: Literal["estimated", "measured"] = "estimated"
    slave_pd: Literal["joint", "task"] = "joint"
    kp_n_m: Pos = 2000.0
    kd_ns_m: NonNeg = 40.0
    wave_impedance_ns_m: Pos = 20.0
    human_force_ki_per_s: NonNeg = 1.0
    hand_damping_ns_m: NonNeg = 2.0
    human_force_ramp_s: NonNeg = 0.5
    operator: Literal["force", "impedance"] = "force"
    hand_stiffness_n_m: Pos = 500.0

    def __post_init__(self):
        defaults = dict(zip(self.__struct_fields__, self.__struct_defaults__))
        if self.kind == "paper":
            for k in defaults:
                _need(k == "kind" or getattr(self, k) == defaults[k], k,
                      'not used by kind = "paper" (the paper\'s scheme has its own laws)')
        elif self.kind != "wave":
            _need(self.wave_impedance_ns_m == defaults["wave_impedance_ns_m"], "wave_impedance_ns_m",
                  'only for kind = "wave"')
        for k in ("kp_n_m", "kd_ns_m", "wave_impedance_ns_m", "human_force_ki_per_s", "hand_damping_ns_m",
                  "human_force_ramp_s", "hand_stiffness_n_m"):
            _finite([getattr(self, k)], k)


class Scenario(_S, kw_only=True):
    run: Run = Run()
    arm: Arm
    surface: Surface
    plant: Plant = Plant()
    slave: Slave
    master: Master
    human: Human
    links: Links = Links()
    channel: Channels = Channels()
    safety: Safety = Safety()
    can: Can = Can()
    scheme: Scheme = Scheme()

    def __post_init__(self):
        n, dim = self.arm.n, self.arm.dim
        _need(self.surface.dim == dim, "surface.kind",
              f"a {self.surface.kind} in {self.surface.dim}-D, but the arm's task space is {dim}-D "
              + ("(planar arm: circle, ellipse, plane with 2-entry point_m/normal)" if dim == 2
                 else "(URDF arm: plane, sphere or cylinder with 3-entry vectors)"))
        _need(len(self.slave.estimator.initial_gradient) == dim, "slave.estimator.initial_gradient",
              f"needs {dim} entries (the arm's task space)")
        _need(len(self.human.path.start_m) == dim, "human.path.start_m",
              f"needs {dim} entries (the arm's task space)")
        _need(n >= dim, "arm", f"{n} joints cannot move the tip in a {dim}-D task space")
        if not self.is_paper_arm:
            _need(self.master.arm is None, "master.arm", "the n-joint master is the slave arm")
            _need(self.scheme.kind == "paper", "scheme.kind",
                  f'"{self.scheme.kind}" is written for the 2-link planar arm (docs/schemes.md); '
                  'other arms run the paper\'s scheme')
        for sec, obj, keys in (("slave.controller", self.slave.controller, ("K_ps", "K_vs", "K_is")),
                               ("human", self.human, ("K_ph", "K_vh", "K_ih"))):
            for k in keys:
                v = getattr(obj, k)
                _need(len(v) == n, f"{sec}.{k}", f"needs {n} entries (one per joint), got {len(v)}")
        _need(len(self.safety.tau_max_nm) == n, "safety.tau_max_nm", f"needs {n} entries (one per joint)")
        _need(self.master.k_Fv + self.human.k_Fh > 0, "master.k_Fv",
              "master.k_Fv + human.k_Fh must be positive (the master's normal force balance)")
        if self.master.arm is not None:
            _need(len(self.master.arm.lengths_m or ()) == n, "master.arm.lengths_m",
                  f"master and slave arms need the same number of joints ({n})")
        if self.plant.engine == "mujoco":
            sf = self.surface
            if sf.side == "outside" and sf.kind in ("circle", "ellipse", "sphere", "cylinder"):
                a, b = (sf.semi_axes_m if sf.kind == "ellipse" else (sf.radius_m,) * 2)
                rho = min(a * a / b, b * b / a)        # the smallest radius of curvature
                _need(self.plant.tip_radius_m < rho, "plant.tip_radius_m",
                      f"the MuJoCo surface is the {sf.kind} shrunk by the tip radius: it must be "
                      f"less than the smallest radius of curvature ({rho:g} m)")
            _need(self.plant.contact_timeconst_s >= 2.0 * self.run.period_s, "plant.contact_timeconst_s",
                  f"MuJoCo needs at least two time steps ({2.0 * self.run.period_s:g} s)")
        surf = self.surface.build()
        start = self.human.path.start_m
        off = surf.phi(start)
        _need(abs(off) < 1e-6, "human.path.start_m",
              f"the start point must lie on the surface (phi = {off * 1e3:.4g} mm)")
        if self.arm.kind == "planar":
            reach = sum(self.arm.lengths_m)
            for k in ("start_m", "end_m"):
                p = getattr(self.human.path, k)
                _need(math.hypot(*p) < reach, f"human.path.{k}", f"out of the arm's reach ({reach} m)")

    @property
    def n(self) -> int:
        return self.arm.n

    @property
    def is_paper_arm(self) -> bool:
        """The 2-link planar arm: the hand-written fast path of every core (bit-identical
        to the paper reference run); everything else takes the n-joint path."""
        return self.arm.kind == "planar" and self.arm.n == 2


def loads(text: str | bytes, source: str = "<string>", fmt: str = "toml") -> Scenario:
    """A scenario from TOML text (or ``fmt = "json"``: the JSON of ``to_dict``)."""
    if isinstance(text, str):
        text = text.encode()
    decode = msgspec.json.decode if fmt == "json" else msgspec.toml.decode
    try:
        return decode(text, type=Scenario)
    except msgspec.ValidationError as e:
        raise ScenarioError(f"{source}: {e}") from None
    except msgspec.DecodeError as e:
        raise ScenarioError(f"{source}: not valid {fmt.upper()}: {e}") from None


def load(path: str | Path) -> Scenario:
    """A scenario file: TOML, or (``.json``) the JSON a run directory's ``scenario.json``
    holds, so a recorded run can be run again as it was."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as e:
        raise ScenarioError(f"{p}: cannot read scenario: {e.strerror}") from None
    return loads(data, str(p), "json" if p.suffix.lower() == ".json" else "toml")


def to_dict(sc: Scenario) -> dict:
    return msgspec.to_builtins(sc)


def replace(sc: Scenario, **sections) -> Scenario:
    """Return a copy with some sections replaced, re-validated (``replace(sc, run=...)``)."""
    d = to_dict(sc)
    for k, v in sections.items():
        d[k] = msgspec.to_builtins(v)
    return msgspec.convert(d, type=Scenario)


def with_ticks(sc: Scenario, ticks: int) -> Scenario:
    """The scenario shortened (or lengthened) to ``ticks`` ticks of its period."""
    return replace(sc, run=msgspec.structs.replace(sc.run, duration_s=ticks * sc.run.period_s))


def positive_int(text: str) -> int:
    """argparse type of ``--ticks``: an integer >= 1 (argparse names the option)."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer (>= 1), got {text!r}")
    return v
