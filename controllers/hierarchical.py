"""The two loops of one truck together (Algorithm 1, steps 3-7), free of any SUMO notion.

Every ``tau1`` the outer DMPC (or a baseline) solves Problem 1 from the truck's error state and
gives the input sequence ``u*(0..h-1|k)`` (32); it is interpolated linearly onto the inner grid
(``controllers.dmpc.interpolate_inputs``). Every ``tau2`` the reference (33)

    zeta(t) = [v_x,pred - u1*(t), u2*(t), gamma_des - u3*(t)]

is formed over the inner horizon and the NMPC (Problem 3) gives ``[F_x, delta_f]``. (33) is
evaluated at each inner step with the predecessor's speed and the desired yaw rate *measured at
that step*, not frozen at the outer instant: between two outer steps the predecessor keeps
changing speed, and the outer loop's input is a speed *difference* (16). Over the inner
horizon each row of (33) has the desired yaw rate and steady sideslip of its own instant, where
the truck will be then, when the coordinator knows the road ahead
(:attr:`TruckMeasurement.gamma_des_ahead`, ``v_y_steady_ahead``), else those of now, held.

The previous outer input ``u(k-1)`` (29b) is kept across everything (a new predecessor, a new
centreline, a phase switch), so the increment bounds hold across switches (bumpless transfer).

With the physical envelope (``controllers.envelope``): the outer loop's lateral speed ``u2`` is
the sideslip of the planned yaw rate, ``u2 = -lever u3`` with the lever of
:func:`controllers.vehicle.sideslip_lever` at the current speed and the road's yaw rate
(``Dmpc(sideslip=True)``), so that ``v_y^r = v_y,steady + u2`` and ``gamma^r`` of (33) are a
steady turn of the model, which the inner loop can hold; and the speed reference is kept within
the truck's reach while its force is at a bound (:func:`within_reach`).

Speed limits (``controllers.speed_limits``; with the envelope): the truck keeps
:attr:`TruckMeasurement.v_x_limit` (the lowest of the lane's, its speed limiter's and the trucks'
legal limit) and ``v_x_max`` through a cap that falls to a lower limit at ``d_speed_limit``
(:func:`~controllers.speed_limits.speed_cap`). The cap cuts the reference (33) over the inner
horizon, holds the inner loop's governor and bounds the outer loop's plan,
``v_x^r = v_pred - u1 <= cap`` of (8). A predecessor faster than the cap (a leader or an
intruder beyond the limit) is followed at the cap: its speed in (16) and (33) is cut at the cap
(:func:`predecessor_speed`) as far as the plan can reach it, so that a truck at its limit sees
neither the predecessor's speed nor its changes above the limit (measured: uncut, a SUMO leader
at 1.2 times the limits that braked for a lower one took the trucks behind it from -1.83 to
-2.85 m/s^2), while a truck more than :data:`WINDUP_LEAD` below its cap is planned as without
it, with the true predecessor's speed in its error model (15a).

Other topologies (Remark 6, (38), ``controllers.topology``): at an outer instant ``k`` a truck
uses its neighbours' *assumed* trajectories ``x_j(1..h|k)``, passed in
:attr:`TruckMeasurement.neighbours`. Timing convention: these come from the neighbours' solves
at the **previous** outer instant ``k-1``, shifted by one step
(:meth:`TruckController.assumed_trajectory`); all trucks solve at the same instant, so none
waits for another. Whoever steps the trucks (the coordinator) must therefore collect every
truck's ``assumed_trajectory()`` *before* it steps any truck at ``k``, not in between.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from controllers.dmpc import (
    Dmpc,
    OuterController,
    OuterResult,
    interpolate_inputs,
    shifted_prediction,
)
from controllers.envelope import EnvelopeParams, InnerLimits, inner_limits, outer_bounds
from controllers.errors import ParameterError
from controllers.kinematics import OuterLoopParams, kinematic_input
from controllers.nmpc import InnerResult, Nmpc
from controllers.speed_limits import speed_cap
from controllers.supervisor import braking_profile
from controllers.vehicle import sideslip_lever

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class TruckMeasurement:
    """What one truck measures and receives at an inner step (plain numbers only)."""

    x: tuple[float, float, float]  # outer error state [e_x [m], e_y [m], e_psi [rad]]
    xhat: tuple[float, float, float]  # [v_x [m/s], v_y [m/s], gamma [rad/s]]
    v_x_pred: float  # speed of the desired predecessor [m/s]
    # desired yaw rate v_x / R of (13b) [rad/s]; with the envelope R is the desired centreline's
    # and the rate of the steady turn's heading is added (PlatoonController._steady_heading_rate)
    gamma_des: float = 0.0
    # state set X_i(k) of the outer loop (Algorithm 1, step 4); None = the default centreline
    x_min: tuple[float, float, float] | None = None
    x_max: tuple[float, float, float] | None = None
    # assumed trajectories x_j(1..h|k) of the neighbours Π_i of (38), each (h, 3), from their
    # previous outer solve (the leader's: zeros); () under predecessor-following. Read only at
    # outer instants. Not compared nor hashed (arrays).
    neighbours: tuple[NDArray[np.float64], ...] = field(default=(), compare=False)
    # deceleration [m/s^2] collision avoidance needs now (above the envelope's d_max), else None
    emergency_deceleration: float | None = None
    # deceleration [m/s^2] collision avoidance asks for within d_max (a vehicle ahead that
    # brakes hard: the outer loop predicts it at its speed), else None: a floor on the braking
    braking_ahead: float | None = None
    gap_manoeuvre: bool = False  # a gap is being opened or closed (gap-generation, a cut-out)
    # lateral speed of the steady turn the road asks for [m/s] (vehicle.steady_sideslip): the
    # reference (33) is v_y^r = v_y_steady + u2, and e_psi is taken from the heading of that turn
    v_y_steady: float = 0.0
    # the minimal-risk manoeuvre after a fault (controllers.supervisor): brake to standstill at
    # (deceleration [m/s^2], jerk [m/s^3]); None in normal driving
    minimal_risk: tuple[float, float] | None = None
    # what the actuators deliver now [F_x [N], delta_f [rad]] (the ECUs' reports), if known: the
    # rate limits of the first command after a take-over start from it
    actuators: tuple[float, float] | None = None
    # the speed limit the truck keeps now [m/s] (controllers.speed_limits: the lane's, with the
    # approach to a lower one ahead, its speed limiter's, the trucks' legal one); v_x_max always
    # applies; inf: no other. Only with the envelope.
    v_x_limit: float = math.inf
    # the road ahead (with the envelope and the road's curvature, PlatoonController._preview):
    # gamma_des and v_y_steady at the inner steps 1..h~ ahead, where the truck will be then; ()
    # holds gamma_des and v_y_steady over the inner horizon, a shorter tuple its last value
    gamma_des_ahead: tuple[float, ...] = ()
    v_y_steady_ahead: tuple[float, ...] = ()


@dataclass(frozen=True)
class TruckCommand:
    """What the truck's controller outputs at an inner step."""

    F_x: float  # longitudinal force [N]
    delta_f: float  # front steer angle [rad]
    zeta: FloatArray  # reference used by the inner loop, shape (h~ + 1, 3)
    inner: InnerResult
    outer: OuterResult | None  # the outer result if the outer loop ran at this step
    # limits that bound the command: "top-speed" (v_x_max), "speed-limit" (v_x_limit below it:
    # the reference or the predecessor's speed was cut at the truck's cap, or the governor holds
    # it), "drive-power"
    limits: tuple[str, ...] = ()
    # collision-avoidance braking at this step (``TruckMeasurement.emergency_deceleration`` was
    # given: the envelope's d_emergency and jerk_emergency bound the command instead)
    emergency: bool = False


#: Largest lead of the outer plan's speed over the truck's [m/s] (anti-windup): a truck that
#: cannot follow (its engine, a fault) does not wind its plan up beyond it. Without it the
#: inner loop, its force saturated, buys speed from the v_y gamma term of (2a) by steering.
#: In normal driving the inner loop lags the plan by at most about 1.6 m/s (gap generation).
WINDUP_LEAD = 2.0

#: Below this speed [m/s], with a speed reference below it over the inner horizon, the truck
#: holds still on its brakes (stop-and-go: ISO 22179 "full speed range ACC" holds at standstill).
HOLD_SPEED = 0.3
#: The braking force of the standstill hold, as a deceleration [m/s^2] (holds on a 10% grade).
HOLD_DECELERATION = 1.0

#: Signs of the outer input ``u = [v_x_pred - v_x^r, v_y^r, gamma_des - gamma^r]`` in (33).
_REFERENCE_SIGNS = np.array([-1.0, 1.0, -1.0])


class TruckController:
    """Outer loop every ``tau1``, inner loop every ``tau2`` (Algorithm 1) for one truck.

    Parameters
    ----------
    outer
        The outer-loop controller (the DMPC, or a baseline).
    inner
        The inner-loop NMPC.
    tau1, tau2
        Outer and inner sampling periods [s]; ``tau1 / tau2`` must be a whole number.
    """

    def __init__(
        self,
        outer: OuterController,
        inner: Nmpc,
        tau1: float,
        tau2: float,
        *,
        envelope: EnvelopeParams | None = None,
        outer_limits: OuterLoopParams | None = None,
    ) -> None:
        ratio = tau1 / tau2
        if round(ratio) < 1 or abs(ratio - round(ratio)) > 1e-9:
            raise ParameterError("tau1", f"tau1 / tau2 must be a whole number, got {tau1} / {tau2}")
        self.outer, self.inner = outer, inner
        self.envelope = envelope
        # the sets the outer loop's per-step bounds may widen to (the scenario's own)
        self.outer_limits = outer_limits
        self._u_inner: tuple[float, float] | None = None  # previous inner command (net force)
        self._u_prev2: FloatArray | None = None  # u(k-2), for the outer loop's jerk bound
        self._emergency = False
        # an emergency ended between outer instants: the realised input is held until the next
        self._restart = False
        self._mrm: tuple[float, int] | None = None  # minimal-risk stop: (v0 [m/s], steps since)
        self.tau1, self.tau2 = tau1, tau2
        self.ratio = round(ratio)
        self._step = 0
        self._u_fine: FloatArray | None = None  # u*(t|k) on the inner grid
        self._offset = 0  # inner steps since the last outer solve
        self.u_prev: FloatArray | None = None  # u(k-1) of (29b)
        self._last_outer: OuterResult | None = None  # the last outer solve's result
        self._last_v = 0.0  # the speed its prediction was made with [m/s]
        self._cap: float | None = None  # the speed cap of the last step [m/s] (speed_cap)

    def reset(self) -> None:
        """Forget everything, including ``u(k-1)`` (a new truck, not a phase switch)."""
        self.outer.reset()
        self.inner.reset()
        self._step = 0
        self._u_fine = None
        self._offset = 0
        self.u_prev = None
        self._last_outer = None
        self._last_v = 0.0
        self._u_inner = None
        self._u_prev2 = None
        self._emergency = False
        self._restart = False
        self._mrm = None
        self._cap = None

    def step(self, m: TruckMeasurement, k: int | None = None) -> TruckCommand:
        """One inner step; runs the outer loop first when step ``k`` is an outer instant.

        ``k`` is the step index of the platoon's clock (steps since it began): the outer
        instants are ``k % (tau1 / tau2) == 0``, the same for every truck of a platoon, also for
        one added mid-run (its first step solves at once, then it joins the common instants).
        ``None`` counts this truck's own steps.

        With an envelope (``controllers.envelope``), the outer loop's input and increment sets
        are those at the current speed, the inner loop's force bounds and rate limits those of
        the truck at this step, and the command adds the resistance the truck expects to the
        net force the NMPC plans (its model (2a) has none). When ``m.emergency_deceleration`` is
        given (the coordinator's collision avoidance: above the envelope's ``d_max``), the speed
        reference becomes a braking ramp at that deceleration (at most ``d_emergency``) and the
        outer loop restarts bumplessly from the realised input once the emergency is over (at
        the next outer instant, the instant of the other trucks' solves (38): the realised input
        is held until then);
        ``m.braking_ahead`` (collision avoidance within ``d_max``) bounds the reference by such a
        ramp too, within the normal envelope. With
        ``m.minimal_risk``, the speed reference is at most a jerk-limited stop from the speed at
        its start (:func:`controllers.supervisor.braking_profile`); both loops keep the lane.
        With the envelope the truck keeps ``m.v_x_limit`` and ``v_x_max`` (module docstring).
        """
        outer_result = None
        env = self.envelope
        v_now = float(m.xhat[0])
        v_top, cap, falling, cut = math.inf, math.inf, False, False
        v_pred = m.v_x_pred
        if env is not None:
            v_top = self.inner.vehicle.v_x_max  # (8)
            limit = min(m.v_x_limit, v_top)
            cap, falling = speed_cap(self._cap, limit, v_now, env.d_speed_limit, self.tau2)
            self._cap = cap
            v_pred = predecessor_speed(m.v_x_pred, cap, v_now)  # of (16), (33)
            cut = v_pred < m.v_x_pred - _CUT_TOLERANCE  # followed at the cap, not at its speed
        a_e = m.emergency_deceleration if env is not None else None
        emergency = a_e is not None
        k = self._step if k is None else k
        holding = False  # the realised input held until the next outer instant
        if self._emergency and not emergency:  # over: restart from what the truck does,
            if k % self.ratio == 0:  # at the outer instants the other trucks solve at (38)
                self.u_prev = None
            else:
                holding = self._restart = True
        elif self._restart and k % self.ratio == 0:
            self.u_prev, self._restart = None, False
        elif self._restart:
            holding = not emergency
        self._emergency = emergency
        if holding and self._u_fine is not None:
            u_now = kinematic_input(v_pred, v_now, m.xhat[1], m.gamma_des, m.xhat[2])
            self._u_fine = np.tile(u_now, (len(self._u_fine), 1))
            self._offset = 0
        elif k % self.ratio == 0 or self._u_fine is None or self.u_prev is None:
            x = np.asarray(m.x, dtype=float)
            # u2 = -lever u3: the sideslip of the planned turn (Dmpc(sideslip=True)), if tied
            lever = None
            if env is not None and isinstance(self.outer, Dmpc) and self.outer.sideslip:
                lever = float(sideslip_lever(self.inner.vehicle, v_now, m.gamma_des))
            if self.u_prev is None:  # start bumplessly from the input the state realises (16)
                self._u_prev2 = None
                self.u_prev = kinematic_input(v_pred, v_now, m.xhat[1], m.gamma_des, m.xhat[2])
                if lever is not None:  # the tie's u2 at the truck's yaw rate
                    self.u_prev[1] = -lever * self.u_prev[2]
            elif env is not None:  # anti-windup: the plan's lead over the truck's speed is bounded
                realised = v_pred - v_now  # u1 of (16) at the truck's speed
                held = min(max(self.u_prev[0], realised - WINDUP_LEAD), realised + WINDUP_LEAD)
                if self._u_prev2 is not None and held != self.u_prev[0]:
                    # u(k-2) moves with it: the jerk bound sees the last increment it had, not
                    # the clamp as a step (which could make the bound unsatisfiable)
                    self._u_prev2 = self._u_prev2.copy()
                    self._u_prev2[0] += held - self.u_prev[0]
                self.u_prev[0] = held
            bounds = None
            if m.x_min is not None and m.x_max is not None:
                bounds = (np.asarray(m.x_min, dtype=float), np.asarray(m.x_max, dtype=float))
            if env is not None and isinstance(self.outer, Dmpc):
                sets = outer_bounds(self.outer.params, env, v_now,
                                    self.outer_limits or self.outer.params,
                                    self.inner.vehicle, v_pred, gap_manoeuvre=m.gap_manoeuvre,
                                    v_max=cap)  # fmt: skip
                outer_result = self.outer.solve(
                    x, v_now, self.u_prev, bounds, neighbours=m.neighbours, input_bounds=sets,
                    u_prev2=self._u_prev2, lever=lever,
                )  # fmt: skip
            elif m.neighbours:
                outer_result = self.outer.solve(
                    x, v_now, self.u_prev, bounds, neighbours=m.neighbours
                )
            else:  # the paper's predecessor-following call, unchanged
                outer_result = self.outer.solve(x, v_now, self.u_prev, bounds)
            self._u_prev2 = self.u_prev
            self.u_prev = outer_result.u0.copy()
            self._last_outer, self._last_v = outer_result, v_now
            self._u_fine = interpolate_inputs(outer_result.u, self.tau1, self.tau2)
            self._offset = 0
        zeta = self.reference(v_pred, m.gamma_des, m.gamma_des_ahead)
        if m.v_y_steady or m.v_y_steady_ahead:
            zeta[:, 1] += _over_horizon(m.v_y_steady, m.v_y_steady_ahead, zeta.shape[0])
        limits = None
        feedforward = 0.0  # the resistance the model (2a) leaves out [N]
        if env is not None:
            vehicle = self.inner.vehicle
            feedforward = vehicle.resistance(v_now)
            if self._u_inner is None and m.actuators is not None:  # taken over: start from these
                self._u_inner = (m.actuators[0] - feedforward, m.actuators[1])
            limits = inner_limits(vehicle, env, v_now, emergency_deceleration=a_e,
                                  u_prev=self._u_inner, v_max=cap)  # fmt: skip
            # the reference at most the cap (falling at d_speed_limit over the horizon)
            caps = np.full(zeta.shape[0], cap)
            if falling:
                caps = np.maximum(cap - env.d_speed_limit * self.tau2 * np.arange(zeta.shape[0]),
                                  min(m.v_x_limit, v_top))  # fmt: skip
            # reported where the truck is within its plan's reach of the cap (a reference above
            # it far beyond the truck's speed is the plan of a new predecessor's first step)
            near = v_now >= cap - WINDUP_LEAD
            cut = cut or (near and bool(np.any(zeta[:, 0] > caps + _CUT_TOLERANCE)))
            zeta[:, 0] = np.minimum(zeta[:, 0], caps)
            brake = min(a_e, env.d_emergency) if a_e is not None else None
            if brake is None and m.braking_ahead is not None:  # within the normal envelope
                brake = min(m.braking_ahead, env.d_max)
            if brake is not None:  # brake along a ramp at the needed deceleration
                ramp = v_now - brake * self.tau2 * np.arange(zeta.shape[0])
                zeta[:, 0] = np.minimum(zeta[:, 0], np.maximum(ramp, 0.0))
        if m.minimal_risk is not None:
            if self._mrm is None:
                self._mrm = (v_now, 0)
            v0, k = self._mrm
            t = self.tau2 * np.arange(k, k + zeta.shape[0])
            zeta[:, 0] = np.minimum(zeta[:, 0], braking_profile(v0, *m.minimal_risk, t))
            self._mrm = (v0, k + 1)
        if limits is not None and self._u_inner is not None:
            zeta[:, 0] = within_reach(zeta[:, 0], m.xhat, self._u_inner[0], limits,
                                      self.inner.vehicle.m, self.tau2)  # fmt: skip
        if limits is None:  # the paper's inner loop: the input set (7) alone
            inner_result = self.inner.solve(m.xhat, zeta)
        else:
            inner_result = self.inner.solve(m.xhat, zeta, limits)
        self._step += 1
        self._offset += 1
        F_net, delta = float(inner_result.u0[0]), float(inner_result.u0[1])
        holding = limits is not None and v_now < HOLD_SPEED and float(zeta[:, 0].max()) < HOLD_SPEED
        if holding:
            # standstill hold: the brakes hold the truck, applied within the jerk limit. The
            # model (2a) would reverse under a braking force, so the NMPC, bounded to v_x >= 0,
            # cannot brake a standing truck, and the resistance fed forward would creep it on.
            prev = self._u_inner[0] if self._u_inner is not None else 0.0
            assert limits is not None
            F_net = max(prev - limits.F_rate * self.tau2, -HOLD_DECELERATION * self.inner.vehicle.m)
            feedforward = 0.0
        self._u_inner = (F_net, delta)
        return TruckCommand(
            F_x=F_net + feedforward,
            delta_f=delta,
            zeta=zeta,
            inner=inner_result,
            outer=outer_result,
            limits=_speed_names(
                () if limits is None or holding else _binding(limits, F_net, self.inner.vehicle.m),
                cut,
                cap < v_top,
            ),
            emergency=emergency,
        )

    def assumed_trajectory(self) -> FloatArray | None:
        """The trajectory this truck's neighbours assume of it at the next outer instant.

        The last outer prediction ``x(0..n|k-1)`` shifted by one step,
        ``[x(2|k-1), .., x(h|k-1), x_next]``, shape ``(h, 3)``: row ``t - 1`` is the assumed
        ``x(t|k)``. If the outer controller is a :class:`~controllers.dmpc.Dmpc`,
        ``x_next = (A(v) + B K) x(h|k-1)``, the terminal law (34) applied once on the LPV model
        (17) at the speed ``v`` of that prediction; otherwise (a baseline, whose prediction is
        one step) the last predicted state is repeated up to ``h`` rows, ``h`` being the outer
        parameters' horizon when the controller has them. See
        :func:`controllers.dmpc.shifted_prediction`.

        It refers to the outer instant of the *last* solve: read it before this truck's next
        outer solve (the coordinator collects all trucks' before stepping any), and hand it to
        the neighbours for that solve.

        Returns
        -------
        ndarray or None
            ``None`` before the first outer solve (and after :meth:`reset`).
        """
        r = self._last_outer
        if r is None:
            return None
        if isinstance(self.outer, Dmpc):
            d = self.outer
            return shifted_prediction(r.x, self._last_v, d.params.tau1, d.terminal.K, d.params.h)
        params = getattr(self.outer, "params", None)
        h = getattr(params, "h", None)
        return shifted_prediction(
            r.x, self._last_v, self.tau1, None, h if isinstance(h, int) else None
        )

    def reference(
        self, v_x_pred: float, gamma_des: float, gamma_des_ahead: tuple[float, ...] = ()
    ) -> FloatArray:
        """Reference (33) over the inner horizon from the current point of ``u*`` on.

        ``gamma_des`` is the desired yaw rate now, ``gamma_des_ahead`` that of the inner steps
        ``1..h~`` (the road ahead; empty: ``gamma_des`` held).
        """
        assert self._u_fine is not None  # set by the first outer solve
        n, k, last = self.inner.params.h + 1, self._offset, len(self._u_fine) - 1
        if k + n - 1 <= last:
            u = self._u_fine[k : k + n]
        else:  # beyond the outer horizon: its last input is held
            u = self._u_fine[np.minimum(np.arange(k, k + n), last)]
        zeta = u * _REFERENCE_SIGNS  # [v_x_pred - u_1, u_2, gamma_des - u_3]
        zeta[:, 0] += v_x_pred
        zeta[:, 2] += _over_horizon(gamma_des, gamma_des_ahead, n)
        return zeta


def _over_horizon(now: float, ahead: tuple[float, ...], n: int) -> FloatArray:
    """``[now, ahead[0], .., ahead[n - 2]]``, the last value held if ``ahead`` is shorter."""
    out = np.full(n, float(ahead[-1]) if ahead else now)
    out[0] = now
    m = min(len(ahead), n - 1)
    out[1 : 1 + m] = ahead[:m]
    return out


def predecessor_speed(v_pred: float, cap: float, v_x: float) -> float:
    """The predecessor's speed of (16), (33) for a truck whose speed is capped at ``cap``.

    ``min(v_pred, cap + max(0, cap - WINDUP_LEAD - v_x))`` [m/s]: at the cap for a truck that
    its plan can take there (the anti-windup keeps the plan within :data:`WINDUP_LEAD` of the
    truck's speed), unchanged for one that is more than that below it; in between the cut rises
    with the distance to the cap, so that it is continuous in the truck's speed.

    Parameters
    ----------
    v_pred
        The desired predecessor's speed [m/s].
    cap
        The truck's speed cap [m/s] (:func:`controllers.speed_limits.speed_cap`).
    v_x
        The truck's speed [m/s].

    Returns
    -------
    float
        The speed [m/s].
    """
    if not v_pred > cap:
        return v_pred
    return min(v_pred, cap + max(0.0, cap - WINDUP_LEAD - v_x))


def within_reach(
    v_ref: FloatArray,
    xhat: tuple[float, float, float],
    F_prev: float,
    limits: InnerLimits,
    m: float,
    tau2: float,
) -> FloatArray:
    """The speed reference ``v_x^r(0..h)`` of (33) kept within the truck's reach (anti-windup).

    While the previous net force ``F_prev`` is at a bound of ``limits`` (within 0.01 m/s^2 of
    ``F_max`` or ``F_min``: the engine's power, the top-speed governor, the deceleration limit),
    the reference is held within the speeds that bound gives from the current speed by (2a),
    ``v_x(t) = v_x(0) + t tau2 (F / m + v_y gamma)`` at the current ``v_y gamma``. A reference
    beyond them cannot be followed, and the NMPC, its force saturated, would buy the missing
    speed from the only other term of (2a) it has, ``v_y gamma``, by steering: on a curve it
    then yaws less than the road (more, braking) and drifts out of its lane (README, "Trucks
    inside the physical envelope"). When the force is not at its bound, as soon as the
    reference falls inside the reach again, and while the truck drives straight
    (:data:`TURNING_YAW_RATE`), the reference is unchanged. (The rate limits are
    left out on purpose: a reference held at the edge of the jerk-limited reach is followed at
    the full jerk until it is reached, and overshoots; measured, a 2 m/s undershoot at the end
    of a gap closing.)

    Parameters
    ----------
    v_ref
        ``v_x^r(0..h)`` [m/s].
    xhat
        ``[v_x, v_y, gamma]`` now [m/s, m/s, rad/s].
    F_prev
        The previous net force command [N].
    limits
        The inner loop's bounds at this step.
    m
        Mass [kg].
    tau2
        Inner sampling period [s].

    Returns
    -------
    ndarray
        The reference speeds [m/s].
    """
    tol = _SATURATED * m
    v_x, v_y, gamma = xhat
    steps = tau2 * np.arange(v_ref.shape[0])
    if abs(gamma) < TURNING_YAW_RATE:  # driving straight: no v_y gamma to buy speed from
        return v_ref
    if F_prev >= limits.F_max - tol:
        out: FloatArray = np.minimum(v_ref, v_x + steps * (limits.F_max / m + v_y * gamma))
        return out
    if F_prev <= limits.F_min + tol:
        out = np.maximum(v_ref, v_x + steps * (limits.F_min / m + v_y * gamma))
        return out
    return v_ref


#: Yaw rate below which a truck drives straight for :func:`within_reach` [rad/s] (a 4 km radius
#: at 20 m/s): there (2a)'s v_y gamma offers the NMPC no speed to buy, and the reference is left
#: alone. Held at the reach on a straight road too, a platoon accelerating behind a leader at
#: its engines' limit passed on 1.26 of its predecessors' spacing errors (> 1.1); left alone,
#: 1.07. (Even 0.5 m/s beyond the reach lets the NMPC trade yaw for speed on a curve.)
TURNING_YAW_RATE = 0.005
#: A net force within this acceleration of its bound is at the bound [m/s^2]; the same for the
#: reference's reach and for the limits a command reports (:func:`_binding`).
_SATURATED = 0.01


#: A reference or predecessor's speed more than this above the cap is cut by it [m/s] (below it,
#: the rounding of a reference that sits at the cap).
_CUT_TOLERANCE = 0.01


def _binding(limits: InnerLimits, F_net: float, m: float) -> tuple[str, ...]:
    """The limits on the net force that the command is at (within 0.01 m/s^2)."""
    if F_net <= limits.F_min + _SATURATED * m:
        return limits.braking
    return limits.active if F_net >= limits.F_max - _SATURATED * m else ()


def _speed_names(binding: tuple[str, ...], cut: bool, below_top: bool) -> tuple[str, ...]:
    """``binding`` with the speed cap's name, if the cap binds.

    The cap binds when it cut the reference or the predecessor's speed, or the governor holds the
    truck at it; it is ``"speed-limit"`` below ``v_x_max``, else ``"top-speed"``.
    """
    name = "speed-limit" if below_top else "top-speed"
    held = cut or "top-speed" in binding
    rest = tuple(b for b in binding if b != "top-speed")
    return (*rest, name) if held else rest
