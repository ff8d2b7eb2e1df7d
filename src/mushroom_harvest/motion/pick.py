"""One pick as an arm trajectory (Algorithm 1 line 9): from the uprooting plan's waypoints to timed
joint segments the real arm can follow.

    approach  RRT-Connect from where the arm is to the pre-grasp pose (``approach_height_m`` above
              the planned grasp, hand open to the plan's width), around the casing and every
              estimated mushroom
    descend   straight down onto the cap (Cartesian, IK every millimetre), neighbours checked
    close     squeeze with the plan's initial grip and let it settle, as the master did
    uproot    the plan's waypoints interpolated (straight lines, slerp) at the plan's own times,
              with the plan's grip-force profile
    lift      straight up to ``lift_clear_m`` above the casing (and clear of every other cap),
              holding the plan's last grip or the plan's initial grip, whichever is larger
    retreat   RRT-Connect to the drop-off pose above the bin, the mushroom in the hand
    drop      open the hand and wait for the mushroom to leave the fingers
    (park)    RRT-Connect back out of the camera's view, only where the arm at the drop-off would
              hide the bed from the next scan (``park_segment``, run by the loop before it scans)
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from ..config import Config, ConfigError
from ..hand import FINGER_JOINT_Z_M, TCP_OFFSET_M, top_down
from ..mushroom.geometry import margin_height
from ..panda import PARK_Q
from ..planning.waypoints import Waypoint
from ..scene import Bed, MushroomSpec
from ..sim.arm import ArmModel, UnreachableError
from ..task import grip_height
from .rrt import plan_joint_path
from .trajectory import Fractions, Segment, check_limits, spline_timing, time_dense_path, time_joint_path

CARTESIAN_STEP_M = 0.001
CLOSE_SETTLE_S = 0.3   # as the planner's master settles after closing (UprootSim.close_on_cap)
CLOSE_AFTER_TOUCH_S = 0.1   # the squeeze settles this long after the fingers reached the cap


@dataclass(frozen=True)
class UprootPlan:
    """What the planner hands to motion: its waypoints, its grip profile, the grasp width."""

    waypoints: Sequence[Waypoint]
    grip_t_s: np.ndarray      # (n,) start time of each control step of the plan (s)
    grip_N: np.ndarray        # (n,) total squeeze commanded in that step (N)
    opening_m: float          # hand opening before closing on the cap
    initial_grip_N: float
    duration_s: float
    freed_rise_m: float = np.inf   # above its grasp by this, the hand holds a freed cap (``freed_rise_m``)
    detach_t_s: float | None = None  # when the master's root failed (s into the plan); None: it did not


FREED_RISE_FACTOR = 2.0   # the hand counts a cap as freed at this many times the longest root stretch


def freed_rise_m(plan_cfg: Config) -> float:
    """How far above its grasp the hand may lift a cap whose root still holds, times
    ``FREED_RISE_FACTOR``: a root under a pull fails at S_y A, where eq. 1's axial stiffness E A / L
    has stretched it by S_y L / E, so the strongest root the planner plans for (``plan_cfg``, from
    ``pipeline.planning_config``: S_y x 1.5, and more for a retry) fails within that stretch
    (1.8 mm by default; 3.6 mm returned). A bend or a twist turns the cap without lifting the hand.
    Higher than this, the root has failed, whatever the master thought."""
    m = plan_cfg.mushroom
    return FREED_RISE_FACTOR * m.yield_stress_Pa * m.root_length_m / m.young_modulus_Pa


def freed_grip_N(grip_N: np.ndarray, rise_m: np.ndarray, freed_rise: float, cfg: Config) -> np.ndarray:
    """The squeeze along an uproot with ``harvest.carry_grip_N`` as its floor from the first sample
    whose hand stands ``freed_rise`` (``freed_rise_m``) or more above its grasp (``rise_m``) on.

    Nothing in the planner's cost holds the squeeze up once its master's root has failed (C_force,
    eq. 6, only penalises force above its threshold), so MPPI's grip noise lets it fall to what
    holds the master's cap (traced: 1.4 N on a 33 g cap at friction 0.31, 80-90% of what friction
    carries), and the real fingers, one contact point on each pad, lose caps there that the master
    keeps (5 of 12 lost caps of a rough-bed
    run were kept with this floor from the real root's failure on). The lift and the transport
    already hold with it (``carry_segments``); from here on the cap hangs from the fingers too."""
    freed = np.maximum.accumulate(np.asarray(rise_m) >= freed_rise)
    return np.where(freed, np.maximum(grip_N, cfg.harvest.carry_grip_N), grip_N)


def interpolate_waypoints(waypoints: Sequence[Waypoint], t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """TCP positions (n, 3) and hand orientations (n, 4) along straight lines / slerp between waypoints."""
    times = np.array([w.t for w in waypoints])
    pos = np.array([w.position for w in waypoints])
    t = np.clip(t, times[0], times[-1])
    p = np.stack([np.interp(t, times, pos[:, k]) for k in range(3)], axis=1)
    if len(waypoints) == 1:
        return p, np.repeat(np.asarray(waypoints[0].orientation)[None], len(t), axis=0)
    rot = Slerp(times, Rotation.from_quat([w.orientation for w in waypoints]))
    return p, rot(t).as_quat()


def blend(pos: np.ndarray, quat: np.ndarray, dt: float, accel_m_s2: float,
          angular_accel_rad_s2: float) -> tuple[np.ndarray, np.ndarray, int]:
    """Round the corners of a piecewise-linear timed path (parabolic blends): a moving average over
    ``n`` samples, with the path held at rest before its start and after its end, bounds the
    acceleration at every corner (the start and stop included) by ``dv / (n dt) <= accel_m_s2`` and
    moves a corner by at most ``dv n dt / 8``. Returns the blended poses (len + n + 1 of them, at
    rest at both ends) and ``n``; sample ``i`` of the result is the path ~``(i - n/2) dt`` in."""
    rot0 = Rotation.from_quat(quat[0])
    rotvec = (rot0.inv() * Rotation.from_quat(quat)).as_rotvec()   # small turns: averaging is fine

    def jump(x: np.ndarray) -> float:
        v = np.diff(x, axis=0) / dt
        return float(np.linalg.norm(np.diff(np.vstack([np.zeros(3), v, np.zeros(3)]), axis=0), axis=1).max())

    n = 2
    if len(pos) > 1:
        n = max(n, int(np.ceil(max(jump(pos) / accel_m_s2, jump(rotvec) / angular_accel_rad_s2) / dt)))
    kernel = np.ones(n) / n

    def smooth(x: np.ndarray) -> np.ndarray:
        padded = np.vstack([np.repeat(x[:1], n, axis=0), x, np.repeat(x[-1:], n, axis=0)])
        return np.stack([np.convolve(padded[:, k], kernel, mode="valid") for k in range(x.shape[1])], axis=1)

    return smooth(pos), (rot0 * Rotation.from_rotvec(smooth(rotvec))).as_quat(), n


MAX_IK_STEP_RAD = 0.2


def polyline_distance(points: np.ndarray, vertices: np.ndarray) -> np.ndarray:
    """Distance of each point (n, 3) to the polyline through ``vertices`` (m, 3)."""
    if len(vertices) == 1:
        return np.linalg.norm(points - vertices[0], axis=1)
    a, b = vertices[:-1], vertices[1:]
    ab = b - a
    denom = np.maximum((ab * ab).sum(axis=1), 1e-18)
    s = np.clip(((points[:, None, :] - a[None]) * ab[None]).sum(axis=2) / denom[None], 0.0, 1.0)
    nearest = a[None] + s[..., None] * ab[None]
    return np.linalg.norm(points[:, None, :] - nearest, axis=2).min(axis=1)


def _no_jumps(path: np.ndarray, what: str) -> None:
    """Dense IK samples must move every joint a little: a big step is a jump between IK branches."""
    step = float(np.abs(np.diff(path, axis=0)).max()) if len(path) > 1 else 0.0
    if step > MAX_IK_STEP_RAD:
        raise UnreachableError(f"the {what}'s IK jumps {step:.2f} rad between neighbouring samples")


def cartesian_line(model: ArmModel, q0: np.ndarray, start: np.ndarray, end: np.ndarray, orientation: np.ndarray,
                   cfg: Config, opening_m: float | None, what: str, margin_m: float | None = None,
                   casing_margin_m: float | None = None, allowed: frozenset[str] = frozenset()) -> Segment:
    """A straight TCP line at fixed orientation, IK-tracked from ``q0``, collision-checked (``margin_m``;
    ``casing_margin_m`` from the casing, default the same; the ``allowed`` pairs not counted) and timed."""
    length = float(np.linalg.norm(end - start))
    n = max(2, int(np.ceil(length / CARTESIAN_STEP_M)) + 1)
    qs = [q0]
    for s in np.linspace(0.0, 1.0, n)[1:]:
        qs.append(model.ik(start + s * (end - start), orientation, qs[-1]))
    path = np.array(qs)
    _no_jumps(path, what)
    for q in path[:: max(1, n // 20)]:
        hits = [hit for hit in model.collisions(q, opening_m, margin_m, casing_margin_m) if hit not in allowed]
        if hits:
            raise UnreachableError(f"the {what} would hit {', '.join(hits)}")
    h = cfg.harvest
    try:
        t, q, qd, qdd = time_dense_path(path, length, h.cartesian_speed_m_s, h.cartesian_accel_m_s2, fractions(cfg))
    except ValueError as exc:
        raise UnreachableError(f"the {what}: {exc}") from None
    return Segment(what, t, q, qd, qdd=qdd)


def fractions(cfg: Config) -> Fractions:
    """The fractions of the Panda's limits the free-space and Cartesian moves use."""
    h = cfg.harvest
    return Fractions(h.speed_fraction, h.accel_fraction, h.jerk_fraction)


def free_move(model: ArmModel, start: np.ndarray, goal: np.ndarray, cfg: Config, name: str,
              opening_m: float | None) -> Segment:
    path = plan_joint_path(model, start, goal, cfg.harvest.rrt_time_s, opening_m)
    try:
        t, q, qd, qdd = time_joint_path(path, fractions(cfg))
    except ValueError as exc:
        raise UnreachableError(f"the {name}: {exc}") from None
    return Segment(name, t, q, qd, qdd=qdd, notes={"rrt_waypoints": float(len(path))})


YAW_STEP_RAD = np.radians(15.0)
MIN_RIM_OVERLAP_M = 0.001   # a raised grip still has the finger plates this far down the cap's rim band
RAISE_TIE_M = 5e-4          # grips raised less than this rank with the unraised ones (grasp_yaw)
_FOOTPRINT = (5, 3)          # height samples across a finger's width and thickness


def finger_footprint(tcp: np.ndarray, yaw_rad: float, opening_m: float, cfg: Config) -> np.ndarray:
    """(x, y) points under the two open fingers of a top-down grasp at ``tcp`` (their bottom faces,
    ``finger_width_m`` by ``finger_thickness_m``, centred ``opening / 2 + thickness / 2`` either
    side of the TCP along the closing direction ``(-sin yaw, cos yaw)``, as ``hand.top_down``)."""
    g = cfg.gripper
    close_dir = np.array([-np.sin(yaw_rad), np.cos(yaw_rad)])
    across = np.array([np.cos(yaw_rad), np.sin(yaw_rad)])
    u = np.linspace(-0.5, 0.5, _FOOTPRINT[0]) * g.finger_width_m
    v = np.linspace(-0.5, 0.5, _FOOTPRINT[1]) * g.finger_thickness_m
    pts = []
    for side in (1.0, -1.0):
        centre = np.asarray(tcp[:2]) + side * close_dir * (opening_m / 2.0 + g.finger_thickness_m / 2.0)
        pts.append(centre + u[:, None, None] * across + v[None, :, None] * close_dir)
    return np.concatenate([p.reshape(-1, 2) for p in pts])


def casing_grip_height(spec: MushroomSpec, bed: Bed, yaw_rad: float, opening_m: float,
                       cfg: Config) -> tuple[float | None, str]:
    """How far up its axis a top-down hand at ``yaw_rad`` holds ``spec`` (``task.grip_height``'s
    sense), with the open fingers' tips ``harvest.finger_casing_clearance_m`` above the highest
    point of ``bed``'s casing under them: the middle of the cap's margin band where that is clear
    (always on a flat casing at the mushroom's root), else higher. The finger plates are flat and
    vertical, so a raised hand still bears on the band, the cap's widest part, as long as the
    plates reach ``MIN_RIM_OVERLAP_M`` down it. (None, why) where they would not."""
    default = grip_height(replace(spec, grip_height_m=None))
    axis_z = float(spec.axis[2])
    tip_below = FINGER_JOINT_Z_M + cfg.gripper.finger_length_m - TCP_OFFSET_M   # tips under the TCP (m)
    need = -np.inf   # a flat casing lies under the root, far below tips at the band
    if not bed.casing.is_flat:
        tcp = np.asarray(spec.position) + spec.axis * default
        pts = finger_footprint(tcp, yaw_rad, opening_m, cfg)
        tips_z = float(np.max(bed.height_at(pts[:, 0], pts[:, 1]))) + cfg.harvest.finger_casing_clearance_m
        need = (tips_z + tip_below - float(spec.position[2])) / axis_z
    height = max(default, need)
    band_top = spec.stem_height + margin_height(spec.cap_height)
    if height - tip_below / axis_z > band_top - MIN_RIM_OVERLAP_M:
        return None, (f"the casing beside the cap stands too high: finger tips "
                      f"{cfg.harvest.finger_casing_clearance_m * 1e3:.0f} mm above it would not reach "
                      f"{MIN_RIM_OVERLAP_M * 1e3:.0f} mm down the cap's rim")
    return float(height), ""


UNMODELLED_HEIGHT_M = 0.003   # scan points this far above the perceived casing stand on it
UNMODELLED_MIN_POINTS = 3      # so many of them in the fingers' way block a grasp (fewer: noise)
POINT_CLEARANCE_M = 0.001      # the open fingers and their descent keep this from such points


def unmodelled_points(cloud: np.ndarray, bed: Bed, specs: Sequence[MushroomSpec],
                      pad_m: float = 0.0015) -> np.ndarray:
    """The fused scan's points that stand ``UNMODELLED_HEIGHT_M`` above the perceived casing and
    that no master mushroom explains (outside every one's cylinder, cap radius plus ``pad_m``,
    root to apex plus ``pad_m``): what the scan saw but no detection became, such as a pin or a
    button too small to detect. The arm's model does not hold them; ``grasp_yaw`` keeps the
    fingers off them."""
    pts = np.asarray(cloud, dtype=float).reshape(-1, 3)
    if len(pts) == 0:
        return pts
    keep = pts[:, 2] > bed.height_at(pts[:, 0], pts[:, 1]) + UNMODELLED_HEIGHT_M
    for sp in specs:
        rel = pts - np.asarray(sp.position)
        along = rel @ sp.axis
        radial = np.linalg.norm(rel - np.outer(along, sp.axis), axis=1)
        inside = (radial < sp.cap_diameter / 2.0 + pad_m) & (along < sp.stem_height + sp.cap_height + pad_m)
        keep &= ~inside
    return pts[keep]


def _points_in_the_way(points: np.ndarray, tcp: np.ndarray, yaw: float, opening_m: float, cfg: Config) -> int:
    """How many ``points`` lie within POINT_CLEARANCE_M of the open hand at ``tcp`` or its descent
    from above (``AnalyticDetector.hand_boxes``: the fingers and the hand, swept upwards)."""
    from ..grasping.analytic import AnalyticDetector, box_distance

    if len(points) == 0:
        return 0
    near = points[np.linalg.norm(points[:, :2] - tcp[:2], axis=1) < 0.1]
    if len(near) == 0:
        return 0
    dist = np.min([box_distance(near, c, r, h) for c, r, h in AnalyticDetector(cfg).hand_boxes(tcp, yaw, opening_m)],
                  axis=0)
    return int(np.sum(dist < POINT_CLEARANCE_M))


def grasp_yaw(model: ArmModel, spec: MushroomSpec, yaw_rad: float, q_seed: np.ndarray, opening_m: float,
              approach_height_m: float, points: np.ndarray | None = None) -> tuple[float, float]:
    """The yaw of the top-down grasp the arm will use and how high up the cap it holds (``spec``'s
    grip height, m up its axis): the detector's ``yaw_rad`` if the hand fits there (its tips clear
    of the casing, ``casing_grip_height``; the open hand at the grasp clear of the other known
    mushrooms by the collision margin and of the casing by half the fingers' casing clearance; IK
    at the grasp and the pre-grasp; and, given the scan's ``points`` the model does not hold
    (``unmodelled_points``), fewer than UNMODELLED_MIN_POINTS of them in the way of the fingers
    and their descent), else the nearest yaw in 15 deg steps that does. Where the casing makes
    the hand hold higher, the yaws with the lowest grip come first. Each yaw has
    a twin ``yaw + pi`` (a parallel-jaw grasp is symmetric); of the two, the one with the most
    margin to the joint limits (the Panda's last joint spans 5.93 rad, less than a turn). Raises
    UnreachableError when none fits, with the first reason of each kind met: a casing too high
    at some yaws, scan points in the way, no IK, a collision."""
    from ..panda import LIMITS

    cfg = model.cfg
    casing_margin = 0.5 * cfg.harvest.finger_casing_clearance_m
    default = grip_height(replace(spec, grip_height_m=None))
    reasons: dict[str, str] = {}   # the first reason of each kind, in the order met

    def refuse(kind: str, why: str) -> None:
        reasons.setdefault(kind, why)

    # each step's grip height (a yaw and its twin share the fingers' footprint); the raised ones
    # after those at the band's middle, lowest first: the more of the rim band the plates cover,
    # the better the cap stays in the fingers as it is lifted out of its hollow
    candidates = []
    for order, k in enumerate((0, 1, -1, 2, -2, 3, -3, 4, -4, 5, -5, 6)):
        yaw0 = float(yaw_rad + k * YAW_STEP_RAD)
        height, why = casing_grip_height(spec, model.bed, yaw0, opening_m, cfg)
        if height is None:
            refuse("casing", why)
            continue
        raised = height - default > RAISE_TIE_M
        candidates.append((height if raised else default, order, yaw0, height))
    model.ignored = {spec.id}
    try:
        for _, _, yaw0, height in sorted(candidates):
            best, best_margin = None, -np.inf
            grasp_tcp = np.asarray(spec.position) + spec.axis * height
            if points is not None:
                n_in_way = _points_in_the_way(points, grasp_tcp, yaw0, opening_m, cfg)   # the twin's are the same
                if n_in_way >= UNMODELLED_MIN_POINTS:
                    refuse("points", f"the open hand would touch {n_in_way} points of the scan that no detection "
                                     "explains (a pin or button too small to detect?)")
                    continue
            for twin in (0.0, np.pi):
                yaw = float((yaw0 + twin + np.pi) % (2 * np.pi) - np.pi)
                orn = top_down(grasp_tcp, yaw).orientation
                try:
                    q = model.ik(grasp_tcp, orn, q_seed, restarts=4)
                    model.ik(grasp_tcp + np.array([0.0, 0.0, approach_height_m]), orn, q, restarts=2)
                except UnreachableError as exc:
                    refuse("ik", str(exc))
                    continue
                hits = model.collisions(q, opening_m, casing_margin_m=casing_margin)
                if hits:
                    refuse("collision", f"the open hand at the grasp would touch {', '.join(hits)}")
                    continue
                margin = float(np.min(np.minimum(q - LIMITS.lower, LIMITS.upper - q)))
                if margin > best_margin:
                    best, best_margin = (yaw, height), margin
            if best is not None:
                return best
    finally:
        model.ignored = set()
    raise UnreachableError(f"no top-down grasp yaw fits: {'; '.join(reasons.values())}")


def lift_segment(model: ArmModel, q_end: np.ndarray, end_p: np.ndarray, end_q: np.ndarray, target: MushroomSpec,
                 cfg: Config, others: Sequence[MushroomSpec] = ()) -> Segment:
    """The straight lift from where an uproot left the arm (``q_end``, TCP ``end_p`` with hand
    orientation ``end_q``) to where the hanging mushroom clears every other one; raises
    UnreachableError where the hand would touch anything on the way (the closed loop asks this
    before it hands over)."""
    lift_p = np.array([end_p[0], end_p[1], _lift_z(model, end_p, target, cfg, others)])
    model.carry(None)     # the freed mushroom slides up past its neighbours: only arm and hand checked
    model.ignored = {target.id}
    # it starts where the plan left the hand, next to the neighbours: contact-free is the test (also
    # with the casing: a plan that ends with a finger on it is refused and re-planned; letting such
    # a lift go, tried once, lost a cap on a flat bed that the re-plan harvested)
    return cartesian_line(model, q_end, end_p, lift_p, end_q, cfg, None, "lift", margin_m=0.0)


def _lift_z(model: ArmModel, end_p: np.ndarray, target: MushroomSpec, cfg: Config,
            others: Sequence[MushroomSpec]) -> float:
    """How high a lift from ``end_p`` goes: ``harvest.lift_clear_m`` above the casing, and high
    enough that the mushroom hanging from the fingers clears every other mushroom's top."""
    hang = target.stem_height + target.cap_height
    tops = [float(np.asarray(sp.apex)[2]) for sp in others]
    return max(end_p[2], model.bed.casing_height + cfg.harvest.lift_clear_m, max(tops, default=0.0) + hang + 0.01)


def escape_segments(model: ArmModel, q_end: np.ndarray, end_p: np.ndarray, end_q: np.ndarray,
                    target: MushroomSpec, cfg: Config, others: Sequence[MushroomSpec] = ()) -> list[Segment]:
    """The way out when the carry cannot be planned from where an uproot left the arm (a closed
    loop that stopped with the hand down among the caps, its fingers on the perceived casing or a
    neighbour): straight up as the lift would go, not counting what the arm already touches at
    its start (a vertical finger moving up leaves the casing below it and slides past a cap beside
    it; anything else met on the way refuses it), then to the park pose with the hand open. Without
    it the arm stayed there, and every later pick of the bed started in collision and was refused.
    Raises UnreachableError where even that is blocked."""
    lift_p = np.array([end_p[0], end_p[1], _lift_z(model, end_p, target, cfg, others)])
    model.carry(None)
    model.ignored = {target.id}
    touching = frozenset(model.collisions(q_end, None, 0.0, None))
    up = cartesian_line(model, q_end, end_p, lift_p, end_q, cfg, None, "escape", margin_m=0.0, allowed=touching)
    model.ignored = set()
    park = free_move(model, up.q[-1], PARK_Q, cfg, "park", cfg.gripper.max_opening_m)
    park.open_to_m = cfg.gripper.max_opening_m
    return [up, park]


def carry_segments(model: ArmModel, q_end: np.ndarray, end_p: np.ndarray, end_q: np.ndarray, grip_N: float,
                   target: MushroomSpec, cfg: Config, others: Sequence[MushroomSpec] = ()) -> list[Segment]:
    """Lift (``lift_segment``), retreat and drop from where an uproot left the arm, carrying with
    ``grip_N`` or ``harvest.carry_grip_N``, whichever is larger (the plan may relax the grip once
    the cap hangs still; the transport shakes it more)."""
    h = cfg.harvest
    segments = [lift_segment(model, q_end, end_p, end_q, target, cfg, others)]
    model.carry(target)
    hold = max(grip_N, h.carry_grip_N)
    segments[-1].grip_N = np.full(len(segments[-1].t), hold)
    yaw = float(Rotation.from_quat(end_q).as_euler("xyz")[2])
    drop_tcp = np.array([h.drop_x_m, h.drop_y_m, model.bed.casing_height + h.drop_z_m])
    q_drop = model.ik(drop_tcp, top_down(drop_tcp, yaw).orientation, segments[-1].q[-1], restarts=4)
    segments.append(free_move(model, segments[-1].q[-1], q_drop, cfg, "retreat", None))
    segments[-1].grip_N = np.full(len(segments[-1].t), hold)
    model.carry(None)
    segments.append(Segment("drop", np.array([0.0, 1e-3]), np.stack([q_drop] * 2), np.zeros((2, 7)),
                            open_to_m=cfg.gripper.max_opening_m, hold_s=h.drop_wait_s))
    for seg in segments:
        bad = check_limits(seg.t, seg.q)
        if bad:
            raise UnreachableError(f"the {seg.name} segment breaks the Panda's {', '.join(bad)} limits")
    return segments


def uproot_end_s(plan: UprootPlan, cfg: Config) -> float:
    """Where the arm leaves the plan for the straight lift (s into it): ``harvest.after_failure_s``
    after the master's root failed, or the plan's end.

    Past the failure the plan carries the freed cap to its goal by MPPI's sampled twists, which
    wander (down as well as up, sideways by several millimetres) and drag the cap's stem over the
    casing; the master's fingers hold it through that, the real ones (one contact point on each
    pad, nothing that stops a cap turning about the line between them) let it turn in the hand and
    drop it (traced on rough beds: 11-34 deg and 7-90 deg of turn in the hand before the cap fell).
    The lift that follows is a straight, collision-checked line up at the carry grip."""
    if plan.detach_t_s is None:
        return plan.duration_s
    return float(min(plan.duration_s, plan.detach_t_s + cfg.harvest.after_failure_s))


def park_segment(model: ArmModel, q_now: np.ndarray, cfg: Config) -> Segment:
    """The move to ``PARK_Q`` (out of every scan view) from ``q_now``, hand open."""
    seg = free_move(model, q_now, PARK_Q, cfg, "park", cfg.gripper.max_opening_m)
    seg.open_to_m = cfg.gripper.max_opening_m
    return seg


def close_hold_s(plan: UprootPlan, target: MushroomSpec, cfg: Config) -> float:
    """How long the closed hand waits before the uproot: the fingers' travel from the plan's opening to
    the cap at ``harvest.grasp_speed_m_s`` and ``CLOSE_AFTER_TOUCH_S`` after they touched it, at least
    ``CLOSE_SETTLE_S`` (the master's settle)."""
    travel_s = max(0.0, 0.5 * (plan.opening_m - target.cap_diameter)) / cfg.harvest.grasp_speed_m_s
    return max(CLOSE_SETTLE_S, travel_s + CLOSE_AFTER_TOUCH_S)


def pick_segments(model: ArmModel, q_now: np.ndarray, plan: UprootPlan, target: MushroomSpec,
                  cfg: Config, others: Sequence[MushroomSpec] = ()) -> list[Segment]:
    """Every segment of one pick, from the arm's configuration ``q_now``; raises UnreachableError.
    ``others``: the other estimated mushrooms (the lift clears their tops)."""
    h = cfg.harvest
    if h.carry_grip_N > cfg.gripper.f_safe_N:
        raise ConfigError(f"harvest.carry_grip_N = {h.carry_grip_N}: above gripper.f_safe_N = "
                          f"{cfg.gripper.f_safe_N} it would bruise every mushroom it carries")
    wp0 = plan.waypoints[0]
    grasp_p, grasp_q = np.asarray(wp0.position), np.asarray(wp0.orientation)
    pre_p = grasp_p + np.array([0.0, 0.0, h.approach_height_m])
    model.ignored = set()
    model.carry(None)
    q_pre = model.ik(pre_p, grasp_q, q_now, restarts=4)
    segments = [free_move(model, q_now, q_pre, cfg, "approach", plan.opening_m)]
    segments[0].open_to_m = plan.opening_m
    model.ignored = {target.id}
    # the descent ends at the grasp, whose fingers keep half their casing clearance (grasp_yaw)
    segments.append(cartesian_line(model, q_pre, pre_p, grasp_p, grasp_q, cfg, plan.opening_m, "descent",
                                   casing_margin_m=0.5 * h.finger_casing_clearance_m))
    q_grasp = segments[-1].q[-1]
    segments.append(Segment("close", np.array([0.0, 1e-3]), np.stack([q_grasp] * 2), np.zeros((2, 7)),
                            grip_N=np.full(2, plan.initial_grip_N), hold_s=close_hold_s(plan, target, cfg),
                            centre=True))
    # uproot: the plan's poses at its own control times
    dt = float(np.median(np.diff(plan.grip_t_s))) if len(plan.grip_t_s) > 1 else cfg.sim.control_dt_s
    t_plan = np.arange(0.0, uproot_end_s(plan, cfg) + 1e-9, dt)
    lines, lines_q = interpolate_waypoints(plan.waypoints, t_plan)
    pos, quat, n_blend = blend(lines, lines_q, dt, cfg.mppi.max_linear_accel_m_s2,
                                cfg.mppi.max_angular_accel_rad_s2)
    t = np.arange(len(pos)) * dt
    qs = [q_grasp]
    for p, o in zip(pos[1:], quat[1:], strict=True):
        qs.append(model.ik(p, o, qs[-1]))
    q_up = np.array(qs)
    _no_jumps(q_up, "uproot")
    # the plan's own timing, stretched only where the arm cannot follow it (full datasheet limits)
    try:
        t_up, q_up, qd_up, qdd_up, stretch = spline_timing(t, q_up, Fractions())
    except ValueError as exc:
        raise UnreachableError(str(exc)) from None
    # the grip at each sample's plan time; the blend lags by n/2 samples
    grip = np.interp(t_up / stretch - 0.5 * n_blend * dt, plan.grip_t_s, plan.grip_N)
    rise = np.interp(t_up / stretch, t, pos[:, 2]) - pos[0, 2]
    grip = freed_grip_N(grip, rise, plan.freed_rise_m, cfg)
    corner_mm = float(polyline_distance(pos, np.array([w.position for w in plan.waypoints])).max() * 1e3)
    segments.append(Segment("uproot", t_up, q_up, qd_up, grip_N=grip, qdd=qdd_up,
                            notes={"time_stretch": stretch, "blend_s": n_blend * dt, "blend_offset_mm": corner_mm}))
    segments += carry_segments(model, q_up[-1], pos[-1], quat[-1], max(float(grip[-1]), plan.initial_grip_N),
                               target, cfg, others)
    for seg in segments:
        bad = check_limits(seg.t, seg.q)
        if bad:
            raise UnreachableError(f"the {seg.name} segment breaks the Panda's {', '.join(bad)} limits")
    return segments
