"""Traffic simulation and the ego expert of the synthetic world (numpy only).

One log = one episode on a `WorldMap`, simulated at 10 Hz (``DT`` = 0.1 s) and logged at 2 Hz.

Vehicles (and cyclists) follow lane-graph paths (``Path`` through lanes and connectors) with an
IDM controller (Treiber et al.): a = a_max [1 - (v / v0)^4 - (s* / gap)^2],
s* = s0 + v T + v dv / (2 sqrt(a_max b)). The desired speed v0 is the minimum over a 60 m preview of
sqrt(v_max(s')^2 + 2 b_c (s' - s)), where v_max is the speed limit capped by the curvature speed
sqrt(a_lat / |kappa|). The gap is the distance to the nearest object in the vehicle's corridor (any
box - vehicles, the ego, pedestrians, cyclists, cones - whose current or 1 s constant-velocity
predicted footprint overlaps the path's lateral band), or to the stop line of a red (or stoppable
yellow) light, or to the entry of a permissive left turn while oncoming traffic is near.
Pedestrians cross crosswalks when every approaching vehicle can stop comfortably (gap acceptance).

The ego (the "human" expert) uses the same controller tuned towards NAVSIM's PDM-Closed (``EGO_IDM``:
the speed limit as target, exponent 10, 1.5 s headway; stops 1 m before a red stop line, so that
PDMS's EP, progress relative to PDM-Closed, stays high), a jerk limit (3.5 m/s^3
unless braking harder than 3 m/s^2 is needed), lane changes (>= 16 m) with a quintic lateral blend - to reach the
lane its route needs for the next turn, or to pass a blocked lane (cones/barriers, a broken-down
car, a slow cyclist) when the target lane is free - and follows a route of lane groups (roadblocks)
through the grid. It brakes for the most restrictive of its constraints (leader, stop line, lane
end), decides once per yellow light whether to stop, does not change into a lane blocked ahead,
slows to ``PASS_SPEED`` past static objects in or next to its lane, and accepts more lateral
acceleration in slow turns than in fast bends (``IDMParams.a_lat_slow``). Scenario knobs per log
(``SCENARIOS``) place a braking lead car, a cut-in, a lane blockage, a crossing pedestrian, a
cyclist, or time the first light to be red.

A log is rejected (and regenerated with the next sub-seed) when at any 10 Hz step the ego box
overlaps another box or an ego footprint corner leaves the drivable area (checked with
``resad_jax.geometry.boxes_overlap`` / ``points_in_polygon``).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Optional

import numpy as np

from resad_jax import geometry as geo
from resad_jax.data.synthetic.world import (
    ALL_RED_S, CROSSWALK_D, LANE_W, STOP_D, TURN_LEFT, TURN_RIGHT, TURN_STRAIGHT, OPPOSITE, Path, WorldMap,
    polyline_tangents)
from resad_jax.pdm.constants import DT, EGO_LENGTH, EGO_WIDTH
from resad_jax.pdm.constants import EGO_REAR_AXLE_TO_CENTER as EGO_REAR_TO_CENTER

STEPS_PER_FRAME = 5  # 2 Hz logging
# nuPlan ego (Chrysler Pacifica): length, width, rear axle -> centre from pdm.constants; the height
# only the synthetic LiDAR / camera world needs.
EGO_HEIGHT = 1.777

SCENARIOS = ("cruise", "lead_brake", "red_light", "blocked_lane", "pedestrian", "cut_in", "cyclist")
SCENARIO_WEIGHTS = (0.10, 0.18, 0.14, 0.16, 0.16, 0.16, 0.10)

# Classes NAVSIM uses.
VEHICLE, PEDESTRIAN, BICYCLE, CONE, BARRIER, GENERIC = (
    "vehicle", "pedestrian", "bicycle", "traffic_cone", "barrier", "generic_object")


@dataclasses.dataclass
class IDMParams:
    a_max: float = 1.5
    b: float = 2.0
    s0: float = 2.5
    T: float = 1.2
    speed_factor: float = 1.0
    a_lat: float = 2.5
    a_min: float = -8.0
    delta: float = 4.0  # IDM acceleration exponent
    b_preview: float = 1.5  # deceleration (m/s^2) planned for speed limits / curves ahead
    # lateral acceleration accepted at low speed (<= 5 m/s), falling linearly to a_lat at 12 m/s;
    # None = a_lat at every speed
    a_lat_slow: Optional[float] = None


# The expert is close to PDM-Closed's IDM (a_max 1.5, b 3.0, headway 1.5 s, exponent 10,
# target = the speed limit) so that NAVSIM's EP (progress / PDM-Closed's) is high; it still slows
# for curves (3 m/s^2 lateral) and limits jerk (see `_vehicle_step`).
# Drivers accept more lateral acceleration in tight slow turns than in fast bends (the comfortable
# lateral acceleration falls with speed, e.g. Reymond et al. 2001; Xu et al. 2015): 3.5 m/s^2 at
# <= 5 m/s (the intersection turns, R ~ 9-14 m) down to 3 m/s^2 from 12 m/s (the road bends are
# unchanged). PDM-Closed does not slow for curvature at all, so a turn taken at 3 m/s^2 left the
# expert's EP below 0.76 of PDM-Closed's progress.
EGO_IDM = IDMParams(a_max=1.5, b=3.0, s0=2.0, T=1.5, speed_factor=1.0, a_lat=3.0, a_min=-8.0, delta=10.0,
                    b_preview=2.5, a_lat_slow=3.5)
STOP_GAP = 1.0  # front bumper -> stop line at rest
PASS_SPEED = 8.0  # m/s, the ego's speed while passing static objects in or next to its lane


@dataclasses.dataclass
class Agent:
    """A box in the world. Path followers have `path`, `s`, `v`; static objects have fixed `xy`."""

    kind: str
    track: str
    length: float
    width: float
    height: float
    color: tuple
    xy: np.ndarray = None
    heading: float = 0.0
    v: float = 0.0
    a: float = 0.0
    # path following
    path: Optional[Path] = None
    elements: list = dataclasses.field(default_factory=list)  # [(element id, start station)]
    s: float = 0.0
    idm: IDMParams = dataclasses.field(default_factory=IDMParams)
    vmax: Optional[np.ndarray] = None  # speed cap per path vertex
    rear_to_center: float = 0.0  # path point -> box centre along the heading
    static: bool = False
    offroad: bool = False
    lane_change_until: float = -1.0  # station where the current lane change ends
    # behaviour flags
    brake_at: float = -1.0
    brake_decel: float = 0.0
    brake_hold: float = 0.0
    brake_target: float = 0.0
    brake_phase: int = 0  # 0 none, 1 braking, 2 holding, 3 done
    brake_hold_until: float = 0.0
    cut_in_at: float = -1.0
    yellow_stop: dict = dataclasses.field(default_factory=dict)  # connector -> stop decided at yellow
    red_commit: dict = dataclasses.field(default_factory=dict)  # connector -> end of the all-red
    done: bool = False
    # pedestrians
    waypoints: Optional[np.ndarray] = None
    wp_index: int = 0
    wait_until: float = 0.0
    crosswalk: int = -1
    crossing: bool = False
    despawn: bool = False
    limit: str = "free"  # what limited the acceleration in the last step (ego tags)

    def box(self) -> np.ndarray:
        """[5] = x, y, heading, length, width of the box centre."""
        pose = np.array([self.xy[0], self.xy[1], self.heading], dtype=np.float64)
        return geo.rear_axle_box(pose, self.rear_to_center, self.length, self.width, xp=np)

    def velocity(self) -> np.ndarray:
        return self.v * np.array([math.cos(self.heading), math.sin(self.heading)])

    def element_at(self, s: Optional[float] = None) -> int:
        s = self.s if s is None else s
        e = self.elements[0][0]
        for eid, s0 in self.elements:
            if s0 <= s + 1e-9:
                e = eid
            else:
                break
        return e


def smoothstep5(u):
    u = np.clip(u, 0.0, 1.0)
    return u ** 3 * (10 - 15 * u + 6 * u * u)


class Episode:
    """Simulates one log. ``run(num_frames)`` returns the logged per-frame states."""

    def __init__(self, world: WorldMap, rng: np.random.Generator, scenario: str,
                 warmup_s: float = 3.0):
        self.w = world
        self.rng = rng
        self.scenario = scenario
        self.t = 0.0
        self.agents: list[Agent] = []
        self._track_n = 0
        self.warmup_s = warmup_s
        self.drivable = world.drivable_polygons()
        self._drv_pad = _pad_polygons(self.drivable)
        self.t0 = float(rng.uniform(0, 200))  # light-cycle offset of this log
        self.driven = []
        self.step_tags = set()
        self.rerouted = False
        self._setup()

    # ------------------------------------------------------------------ helpers
    def _token(self) -> str:
        return "%016x" % int(self.rng.integers(0, 2 ** 63))

    def light(self, connector: int) -> int:
        return self.w.light_state(connector, self.t + self.t0)

    def _build_path(self, elements: list, prefix: Optional[np.ndarray] = None):
        """Concatenate element centrelines (optionally after a prefix polyline). Returns
        (Path, [(eid, start station)], vmax per vertex)."""
        pts = [] if prefix is None else [prefix]
        starts = []
        s_acc = 0.0 if prefix is None else float(np.sum(np.linalg.norm(np.diff(prefix, axis=0), axis=1)))
        limits = [] if prefix is None else [np.full(len(prefix), np.nan)]
        last = None if prefix is None else prefix[-1]
        for eid in elements:
            xy = self.w.element_path(eid).xy
            if last is not None:
                # skip points that coincide with / lie behind the junction
                if np.linalg.norm(xy[0] - last) < 1e-6:
                    xy = xy[1:]
                s_acc += float(np.linalg.norm(xy[0] - last)) if len(xy) else 0.0
            starts.append((eid, s_acc))
            if len(xy) > 1:
                s_acc += float(np.sum(np.linalg.norm(np.diff(xy, axis=0), axis=1)))
            pts.append(xy)
            el = self.w.element(eid)
            limits.append(np.full(len(xy), el.speed_limit if el.speed_limit else 11.18))
            if len(xy):
                last = xy[-1]
        allp = np.concatenate(pts)
        lim = np.concatenate(limits)
        # fill NaN limits (prefix) with the first element's
        first = next((x for x in lim if not np.isnan(x)), 11.18)
        lim = np.where(np.isnan(lim), first, lim)
        keep = np.concatenate([[True], np.linalg.norm(np.diff(allp, axis=0), axis=1) > 1e-6])
        path = Path(allp[keep])
        return path, starts, lim[keep]

    def _vmax(self, path: Path, limits: np.ndarray, idm: IDMParams) -> np.ndarray:
        k = np.abs(path.curvature)
        # smooth curvature a little (max over +-2 m)
        kk = np.maximum.reduce([np.roll(k, i) for i in range(-2, 3)])
        kk = np.maximum(kk, 1e-4)
        if idm.a_lat_slow is None:
            vcurve = np.sqrt(idm.a_lat / kk)
        else:
            # the speed v whose lateral acceleration v^2 kappa equals the speed-dependent limit
            # a(v) = interp(v, [5, 12], [a_lat_slow, a_lat]): kappa(v) = a(v) / v^2 falls with v
            vg = np.linspace(0.5, 40.0, 800)
            kg = np.interp(vg, [5.0, 12.0], [idm.a_lat_slow, idm.a_lat]) / vg ** 2
            vcurve = np.interp(kk, kg[::-1], vg[::-1])
        return np.minimum(limits * idm.speed_factor, vcurve)

    def _set_path(self, ag: Agent, elements: list, s_on_first: float = 0.0, prefix=None):
        path, starts, lim = self._build_path(elements, prefix)
        ag.path, ag.elements = path, starts
        ag.vmax = self._vmax(path, lim, ag.idm)
        ag.s = s_on_first
        self._update_pose(ag)

    def _update_pose(self, ag: Agent):
        xy, h = ag.path.interp(ag.s)
        ag.xy, ag.heading = xy, float(h)

    def _new_agent(self, kind, lwh, color=None, **kw) -> Agent:
        self._track_n += 1
        if color is None:
            color = tuple(int(x) for x in self.rng.integers(30, 235, 3))
        return Agent(kind=kind, track=self._token(), length=lwh[0], width=lwh[1], height=lwh[2],
                     color=color, **kw)

    def _random_vehicle_dims(self):
        r = self.rng.uniform()
        if r < 0.08:
            return (float(self.rng.uniform(8, 11)), 2.5, 3.2)  # bus / truck
        return (float(self.rng.uniform(4.2, 5.2)), float(self.rng.uniform(1.75, 2.0)),
                float(self.rng.uniform(1.45, 1.9)))

    # ------------------------------------------------------------------ route
    def _plan_route(self, start_lane: int, n_turns: int = 6) -> list:
        """Lane-group route from the group of start_lane: list of (group id, group-connector id)
        pairs, the last with connector None. Avoids dead-end stubs."""
        w = self.w
        gid = w.lanes[start_lane].group
        route = []
        for _ in range(n_turns):
            g = w.groups[gid]
            if g.to_int is None:
                route.append((gid, None))
                return route
            opts = []
            for gc in w.group_connectors.values():
                if gc.from_group != gid:
                    continue
                tg = w.groups[gc.to_group]
                if tg.to_int is None:  # leads into a stub
                    continue
                turn = w.connectors[gc.connectors[0]].turn
                opts.append((turn, gc.id))
            if not opts:
                route.append((gid, None))
                return route
            weights = np.array([{TURN_STRAIGHT: 0.5, TURN_LEFT: 0.25, TURN_RIGHT: 0.25}[t] for t, _ in opts])
            k = int(self.rng.choice(len(opts), p=weights / weights.sum()))
            route.append((gid, opts[k][1]))
            gid = w.group_connectors[opts[k][1]].to_group
        route.append((gid, None))
        return route

    def _route_elements_from(self, lane: int) -> list:
        """Lane-level elements from `lane` along the ego route (stops where the lane cannot make the
        route's next turn)."""
        w = self.w
        out = [lane]
        gid = w.lanes[lane].group
        idx = next((i for i, (g, _) in enumerate(self.route) if g == gid), None)
        if idx is None:
            return out
        cur = lane
        for g, gc in self.route[idx:]:
            if gc is None:
                break
            con = next((c for c in w.group_connectors[gc].connectors if w.connectors[c].exit_lane == cur), None)
            if con is None:
                break
            cur = w.connectors[con].entry_lane
            out += [con, cur]
        return out

    def required_lane_index(self, gid: int, current_index: int) -> int:
        idx = next((i for i, (g, _) in enumerate(self.route) if g == gid), None)
        if idx is None or self.route[idx][1] is None:
            return current_index
        con = self.w.connectors[self.w.group_connectors[self.route[idx][1]].connectors[0]]
        if con.turn == TURN_LEFT:
            return 0
        if con.turn == TURN_RIGHT:
            return len(self.w.groups[gid].lanes) - 1
        return current_index

    def route_roadblocks(self) -> list:
        ids = []
        for g, gc in self.route:
            ids.append(g)
            if gc is not None:
                ids.append(gc)
        return ids

    # ------------------------------------------------------------------ setup
    def _setup(self):
        w, rng = self.w, self.rng
        internal = [l for l in w.lanes.values() if not (l.stub_in or l.stub_out)]
        for _ in range(100):
            lane = internal[int(rng.integers(len(internal)))]
            self.route = self._plan_route(lane.id)
            if len(self.route) >= 4:
                break
        need = self.required_lane_index(lane.group, lane.index)
        lane = w.lanes[w.groups[lane.group].lanes[need]]
        self.ego_lane0 = lane.id
        ego = self._new_agent(VEHICLE, (EGO_LENGTH, EGO_WIDTH, EGO_HEIGHT), color=(200, 200, 200))
        ego.idm = dataclasses.replace(EGO_IDM)
        ego.rear_to_center = EGO_REAR_TO_CENTER
        self.ego = ego
        sc = self.scenario
        L = lane.path.length
        if sc == "red_light":
            s_start = max(L - float(rng.uniform(50, 110)), 5.0)
        elif sc == "cut_in":  # early on the lane: the cut-in needs > 40 m of lane left when it starts
            s_start = float(rng.uniform(2.0, 12.0))
        else:
            s_start = float(rng.uniform(5.0, max(L * 0.45, 6.0)))
        self._set_path(ego, self._route_elements_from(lane.id), s_start)
        v_lim = lane.speed_limit
        ego.v = float(rng.uniform(0.7, 1.0)) * min(v_lim, float(ego.vmax[np.searchsorted(ego.path.s, s_start)]))
        if sc == "red_light":
            # choose the log's light offset so that the ego's movement is red from before the first
            # logged frame until after it arrives: the ego approaches a light that is red in every
            # scene of the approach (NAVSIM's PDM-Closed only sees red, not yellow, at t = 0, so a
            # light turning red during the 4 s future makes any expert that stops "slow")
            con = next((e for e, _ in ego.elements if e in w.connectors), None)
            if con is not None:
                # arrival: cruise, then ~v / (2 b) lost braking to the line
                arrive = (L - s_start) / max(ego.v, 3.0) + max(ego.v, 3.0) / 3.0
                # ... and, where the cycle allows, green again ~4 s after stopping (a start from
                # the stop line inside the log rather than a long wait)
                red = lambda t: w.light_state(con, t) == 2  # noqa: E731
                cands = [float(t0) for t0 in np.arange(0, 200, 0.5)
                         if red(self.warmup_s - 1.0 + t0) and red(self.warmup_s + arrive + 1.0 + t0)]
                short = [t0 for t0 in cands if not red(self.warmup_s + arrive + 4.0 + t0)]
                if short or cands:
                    self.t0 = (short or cands)[0]
        self._spawn_background(ego)
        self._spawn_scenario(ego)
        self.ped_spawn_next = 0.0

    def _free_at(self, xy, radius) -> bool:
        for ag in self.agents + [self.ego]:
            if ag.xy is not None and np.linalg.norm(ag.xy - xy) < radius:
                return False
        return True

    def _spawn_vehicle_on(self, lane_id: int, s: float, v: float, kind=VEHICLE, lwh=None,
                          elements=None, force: bool = False) -> Optional[Agent]:
        """A vehicle on `lane_id` at station `s`; `elements` (starting with lane_id) fixes its
        route (default: random). force: remove moving agents within 8 m instead of giving up."""
        lwh = lwh or self._random_vehicle_dims()
        ag = self._new_agent(kind, lwh)
        ag.idm = IDMParams(speed_factor=float(self.rng.uniform(0.8, 1.05)), T=float(self.rng.uniform(1.0, 1.6)))
        ag.rear_to_center = lwh[0] * 0.5 - 0.9
        if elements is None:
            elements = [lane_id]
            self._extend_random(elements, 3)
        self._set_path(ag, list(elements), s)
        if force:
            c = ag.box()[:2]
            self.agents = [a for a in self.agents if a.static or a.xy is None
                           or np.linalg.norm(a.box()[:2] - c) > lwh[0] / 2 + 6.0]
            if np.linalg.norm(self.ego.box()[:2] - c) < lwh[0] / 2 + 4.0:
                return None
        elif not self._free_at(ag.box()[:2], lwh[0] / 2 + 6.0):
            return None
        ag.v = v
        self.agents.append(ag)
        return ag

    def _extend_random(self, elements: list, n: int):
        for _ in range(n):
            last = elements[-1]
            succ = self.w.successors(last)
            if not succ:
                return
            elements.append(succ[int(self.rng.integers(len(succ)))])

    def _spawn_background(self, ego: Agent):
        w, rng = self.w, self.rng
        for lane in w.lanes.values():
            d = np.linalg.norm(lane.path.xy - ego.xy[None], axis=1).min()
            if d > 120:
                continue
            s = float(rng.uniform(3, 30))
            while s < lane.path.length - 8:
                xy, _ = lane.path.interp(s)
                if np.linalg.norm(xy - ego.xy) > 14:
                    self._spawn_vehicle_on(lane.id, s, float(rng.uniform(0.5, 1.0)) * lane.speed_limit)
                s += float(rng.uniform(20, 60))
        # parked cars in carparks (static, annotated)
        for sb in w.static_boxes:
            ag = self._new_agent(sb["name"], sb["lwh"], color=sb["color"], static=True, offroad=True)
            ag.xy = np.array(sb["xy"], float)
            ag.heading = float(sb["heading"])
            self.agents.append(ag)
        # pedestrians on walkways near the ego route
        for cw in w.crosswalks:
            c = cw.polygon.mean(axis=0)
            if np.linalg.norm(c - ego.xy) < 150 and rng.uniform() < 0.35:
                self._spawn_pedestrian(cw, wait=float(rng.uniform(0, 12)))

    def _spawn_pedestrian(self, cw, wait: float = 0.0, reverse=None):
        rng = self.rng
        reverse = bool(rng.uniform() < 0.5) if reverse is None else reverse
        a, b = (cw.end, cw.start) if reverse else (cw.start, cw.end)
        along = (b - a) / np.linalg.norm(b - a)
        side = np.array([-along[1], along[0]])
        jitter = side * float(rng.uniform(-1.2, 1.2))
        # after crossing walk along the walkway for 25 m
        road_dir = side if rng.uniform() < 0.5 else -side
        if cw.intersection is not None:  # walk away from the intersection (not into it)
            cen = self.w.intersections[cw.intersection].center
            if np.dot(road_dir, b - cen) < 0:
                road_dir = -road_dir
        wps = np.array([a + jitter, b + jitter, b + jitter + road_dir * 25.0])
        ag = self._new_agent(PEDESTRIAN, (0.7, 0.7, float(rng.uniform(1.55, 1.9))))
        ag.waypoints, ag.wp_index = wps, 1
        ag.xy = wps[0].copy()
        ag.heading = math.atan2(along[1], along[0])
        ag.v = 0.0
        ag.idm = IDMParams(speed_factor=float(rng.uniform(1.1, 1.6)))  # walking speed
        ag.wait_until = self.t + wait
        ag.crosswalk = self.w.crosswalks.index(cw)
        self.agents.append(ag)
        return ag

    def _spawn_scenario(self, ego: Agent):
        w, rng, sc = self.w, self.rng, self.scenario
        ego_lane = w.lanes[self.ego_lane0]
        grp = w.groups[ego_lane.group]

        def clear_lane_ahead(lane_id, s_lo, s_hi):
            lane_path = w.lanes[lane_id].path
            for ag in list(self.agents):
                if ag.static or ag.path is None:
                    continue
                if ag.element_at() == lane_id and s_lo <= ag.s <= s_hi:
                    self.agents.remove(ag)

        if sc in ("lead_brake", "cut_in", "cyclist", "blocked_lane"):
            clear_lane_ahead(self.ego_lane0, ego.s - 10, ego.s + 90)
        if sc == "lead_brake":
            gap = float(rng.uniform(18, 32))
            s = ego.s + EGO_LENGTH + gap
            if s < ego_lane.path.length - 5:
                ag = self._spawn_vehicle_on(self.ego_lane0, s, ego.v * float(rng.uniform(0.9, 1.1)),
                                            lwh=(4.7, 1.9, 1.6), force=True,
                                            elements=self._route_elements_from(self.ego_lane0))
                if ag is not None:
                    ag.brake_at = self.warmup_s + float(rng.uniform(1.0, 6.0))
                    ag.brake_decel = float(rng.uniform(2.0, 3.8))
                    ag.brake_target = float(rng.choice([0.0, 0.0, 0.4])) * ag.v
                    ag.brake_hold = float(rng.uniform(1.0, 4.0))
        elif sc == "cut_in":
            other = [l for l in grp.lanes if l != self.ego_lane0]
            if other:
                ol = other[0]
                clear_lane_ahead(ol, ego.s - 15, ego.s + 100)
                s = ego.s + float(rng.uniform(22, 32))
                if s < w.lanes[ol].path.length - 40:
                    ag = self._spawn_vehicle_on(ol, s, ego.v * float(rng.uniform(1.0, 1.1)),
                                                lwh=(4.6, 1.9, 1.55), force=True)
                    if ag is not None:
                        ag.cut_in_at = self.warmup_s + float(rng.uniform(0.3, 1.5))
                        # as fast as the ego (which drives at the speed limit) so that it stays ahead
                        # until it cuts in
                        ag.idm = dataclasses.replace(ag.idm, speed_factor=float(rng.uniform(1.0, 1.08)), a_max=2.0)
        elif sc == "cyclist":
            ln = grp.lanes[-1]
            s = ego.s + float(rng.uniform(20, 45))
            if s < w.lanes[ln].path.length - 10:
                ag = self._spawn_vehicle_on(ln, s, 4.5, kind=BICYCLE, lwh=(1.8, 0.7, 1.7), force=True)
                if ag is not None:
                    ag.idm = IDMParams(speed_factor=float(rng.uniform(0.3, 0.45)), a_max=0.8)
                    ag.rear_to_center = 0.0
        elif sc == "blocked_lane":
            # block the ego's planned lane max(40, 4.5 v + 25) to +70 m ahead, at least 15 m after the lane's start and
            # 45 m before its end (room to pass and, if the route needs it, to change back)
            cands = []
            for eid, s0 in ego.elements:
                if eid not in w.lanes:
                    continue
                ln = w.lanes[eid]
                if len(w.groups[ln.group].lanes) < 2:
                    continue
                # far enough that the ego can pass at its speed (lane change lc_len + v + 3 m,
                # decided within 90 m) instead of braking to a stop in front of it
                near = max(40.0, 4.5 * ego.v + 25.0)
                # beyond an intersection: 45 m after the lane's start (the ego only starts lane
                # changes on lanes, so it needs that room after the connector)
                lo = max(ego.s + near, s0 + (15.0 if eid == self.ego_lane0 else 45.0))
                hi = min(ego.s + near + 70.0, s0 + ln.path.length - 45.0)
                if hi > lo:
                    cands.append((lo, hi, ln))
            if cands:
                lo, hi, ln = cands[0]
                # the side the ego will pass on (`_ego_lane_logic`: the lane to the left if there
                # is one): a taper of cones starts on the far side of the lane from the open lane
                # and closes towards it (MUTCD-like), so the first cone is the farthest from the
                # passing path
                open_side = 1.0 if ln.index > 0 else -1.0
                s_b = float(rng.uniform(lo, hi))
                (p, h) = ego.path.interp(s_b)
                fwd = np.array([math.cos(h), math.sin(h)])
                left = np.array([-fwd[1], fwd[0]])
                kind = rng.choice(["cones", "barrier", "broken_car"])
                objs = []
                if kind == "broken_car":
                    objs.append((VEHICLE, p + fwd * 2.0, h, (4.7, 1.9, 1.6)))
                    for k in range(3):
                        objs.append((CONE, p - fwd * (3.0 + 2.0 * k) + left * open_side * (1 - k) * 0.4, h,
                                     (0.4, 0.4, 0.7)))
                elif kind == "barrier":
                    objs.append((BARRIER, p, h + math.pi / 2, (2.5, 0.5, 1.1)))
                    objs.append((BARRIER, p + fwd * 3.0, h + math.pi / 2, (2.5, 0.5, 1.1)))
                    objs.append((CONE, p - fwd * 4.0, h, (0.4, 0.4, 0.7)))
                else:
                    for k in range(5):
                        objs.append((CONE, p + fwd * 3.0 * k + left * open_side * (0.35 * k - 0.7), h,
                                     (0.4, 0.4, 0.7)))
                for kd, xy, hh, lwh in objs:
                    col = {CONE: (255, 120, 0), BARRIER: (220, 40, 40)}.get(kd, (90, 90, 95))
                    ag = self._new_agent(kd, lwh, color=col, static=True)
                    ag.xy, ag.heading = np.asarray(xy, float), float(hh)
                    self.agents.append(ag)
                # no moving traffic parked inside the blockage
                self.agents = [a for a in self.agents if a.static or a.xy is None
                               or np.linalg.norm(a.xy - p) > 12.0]
        elif sc == "pedestrian":
            # a pedestrian waiting at the first crosswalk on the route ahead (mid-block ones first:
            # at intersections the light often stops the ego anyway)
            best = None
            for k, cw in enumerate(w.crosswalks):
                c = cw.polygon.mean(axis=0)
                s_c, lat, _ = ego.path.project(c[None], ego.s + 25, ego.s + 150)
                if abs(lat[0]) < 7 and ego.s + 25 < s_c[0] < ego.s + 150:
                    key = (cw.intersection is not None, s_c[0])
                    if best is None or key < best[2]:
                        best = (s_c[0], cw, key)
            if best is not None:
                arrive = (best[0] - ego.s) / max(ego.v, 3.0)
                for _ in range(int(rng.integers(1, 3))):
                    self._spawn_pedestrian(best[1], wait=self.warmup_s + max(0.0, arrive - float(rng.uniform(4, 8))))

    # ------------------------------------------------------------------ perception
    def _obstacle_points(self, skip=None):
        """Obstacle arrays for this step: dict(agents [M], pts [M, 8, 2] (footprint corners now and
        after 1 s at constant velocity), centre [M, 2], vel [M, 2]). Off-road parked cars are left
        out (they never enter a lane)."""
        ags = [ag for ag in self.agents + [self.ego]
               if not (ag.xy is None or ag.despawn or (ag.static and ag.offroad))]
        boxes = np.stack([ag.box() for ag in ags])
        vel = np.stack([ag.velocity() for ag in ags])
        c = geo.box_corners(boxes)
        mv = (np.array([ag.v for ag in ags]) > 0.3)[:, None, None]
        pts = np.concatenate([c, c + vel[:, None, :] * mv], axis=1)
        return dict(agents=ags, pts=pts, centre=boxes[:, :2], vel=vel)

    def _leader(self, ag: Agent, obs, path: Optional[Path] = None, s: Optional[float] = None,
                half_width: Optional[float] = None, horizon: float = 70.0):
        """Nearest corridor object ahead: (gap, speed along path, agent) or (inf, 0, None)."""
        path = path or ag.path
        s = ag.s if s is None else s
        front = ag.rear_to_center + ag.length / 2
        hw = (ag.width / 2 + 0.35) if half_width is None else half_width
        pos = path.interp(s)[0]
        d = np.abs(obs["centre"] - pos[None]).max(axis=1)
        sel = np.nonzero(d < horizon + 12)[0]
        sel = np.array([i for i in sel if obs["agents"][i] is not ag], dtype=int)
        if len(sel) == 0:
            return (math.inf, 0.0, None)
        P = obs["pts"][sel]  # [m, 8, 2]
        m = len(sel)
        allp = np.concatenate([P.reshape(-1, 2), obs["centre"][sel]])
        ss, lat, _ = path.project(allp, s - 12, s + horizon)
        cs = ss[m * 8:]
        ss = ss[: m * 8].reshape(m, 8)
        lat = lat[: m * 8].reshape(m, 8)
        inb = np.abs(lat) <= hw + 0.01
        straddle = (lat.min(1) < -hw) & (lat.max(1) > hw)
        hit = (inb.any(1) | straddle) & (cs >= s + front - 0.5) & (cs < path.length + 2) & (ss.max(1) > s - 12)
        if not np.any(hit):
            return (math.inf, 0.0, None)
        smin = np.where(inb.any(1), np.where(inb, ss, np.inf).min(1), ss.min(1))
        gap = np.where(hit, smin - (s + front), np.inf)
        k = int(np.argmin(gap))
        kk = int(np.clip(np.searchsorted(path.s, cs[k]), 0, len(path.s) - 1))
        h = path.heading[kk]
        vlon = float(np.dot(obs["vel"][sel[k]], [math.cos(h), math.sin(h)]))
        return (float(gap[k]), max(vlon, 0.0), obs["agents"][sel[k]])

    def _stop_constraints(self, ag: Agent):
        """Gap to a red-light stop line or a left-turn yield point ahead (or inf)."""
        w = self.w
        front = ag.rear_to_center + ag.length / 2
        best, why = math.inf, None
        for eid, s0 in ag.elements:
            if eid not in w.connectors or s0 < ag.s + front - 6.0:
                continue
            if s0 > ag.s + 90:
                break
            con = w.connectors[eid]
            st = self.light(eid)
            # the stop line is the connector start; at rest the IDM keeps its jam distance s0, so the
            # front bumper stops STOP_GAP before the line (PDM-Closed: 1 m before a red connector)
            line_gap = s0 - (ag.s + front)
            gap = line_gap - STOP_GAP + ag.idm.s0
            if line_gap > -0.5:
                stop = st == 2
                if st == 1:
                    # yellow: decided once per light (a driver does not brake, then go): go if the
                    # front crosses the line before red at the current speed or if stopping needs
                    # the controller to brake harder than 3 m/s^2 now (the IDM brakes well above
                    # the kinematic v^2 / 2d close to the line: a v^2 / 6 m test let the expert
                    # commit to 5-8 m/s^2 stops), else stop
                    if eid not in ag.yellow_stop:
                        ttr = self._time_to_red(eid)
                        ag.yellow_stop[eid] = bool(line_gap > ag.v * ttr - 1.0
                                                   and self._idm_acc(ag, gap, 0.0) > -3.0)
                    stop = ag.yellow_stop[eid]
                elif st == 2 and ag.yellow_stop.get(eid) is False:
                    # committed to go at yellow but held back (e.g. behind a slower car): enter on
                    # the early red, inside the all-red clearance interval, rather than brake at
                    # > 3 m/s^2 (the interval exists to clear such vehicles); else stop
                    until = ag.red_commit.setdefault(eid, self.t + ALL_RED_S)
                    v = max(ag.v, 0.1)
                    stop = not (self.t + line_gap / v < until and v * v / (2 * max(line_gap, 0.1)) > 3.0)
                elif st == 0:
                    ag.yellow_stop.pop(eid, None)
                    ag.red_commit.pop(eid, None)
                if stop:
                    if gap < best:
                        best, why = gap, "red_light"
                    break
            if con.turn == TURN_LEFT and s0 >= ag.s + front - 1.0:
                g2 = s0 - (ag.s + front)
                if self._oncoming_near(con) and g2 < best:
                    best, why = g2, "yield_left"
            break
        return best, why

    def _time_to_red(self, connector: int, horizon: float = 4.0) -> float:
        """Seconds until the connector's light turns red (`horizon` if not within it)."""
        for k in range(int(horizon / DT) + 1):
            if self.w.light_state(connector, self.t + self.t0 + k * DT) == 2:
                return k * DT
        return horizon

    def _oncoming_near(self, con) -> bool:
        """True while a vehicle approaches or occupies the opposing straight movement."""
        w = self.w
        inter = w.intersections[con.intersection]
        # incoming arm of the left-turner
        arm = next(a for a, g in inter.incoming.items() if w.lanes[con.exit_lane].group == g)
        opp_group = inter.incoming[OPPOSITE[arm]]
        opp_lanes = set(w.groups[opp_group].lanes)
        opp_conns = set()
        for l in opp_lanes:
            opp_conns.update(w.lanes[l].successors)
        for ag in self.agents + [self.ego]:
            if ag.path is None or ag.despawn or ag.kind not in (VEHICLE, BICYCLE):
                continue
            e = ag.element_at()
            if e in opp_conns and w.connectors[e].turn != TURN_LEFT:
                return True
            if e in opp_lanes:
                rem = w.lanes[e].path.length - float(w.lanes[e].path.project(ag.xy[None])[0][0])
                if rem < 12 + 6.0 * ag.v and ag.v > 0.5 or rem < 8:
                    # will it go through? if its light is red and it is stopped, no
                    nxt = [x for x, _ in ag.elements if x in w.connectors]
                    if nxt and self.light(nxt[0]) == 2 and rem > 4:
                        continue
                    return True
        return False

    # ------------------------------------------------------------------ control
    def _idm_acc(self, ag: Agent, gap: float, v_lead: float, v_cap: float = math.inf) -> float:
        p = ag.idm
        # desired speed from preview
        i0 = int(np.searchsorted(ag.path.s, ag.s))
        i1 = int(np.searchsorted(ag.path.s, ag.s + 60.0))
        seg = slice(i0, max(i1, i0 + 1))
        ds = np.maximum(ag.path.s[seg] - ag.s, 0.0)
        v0 = float(np.min(np.sqrt(ag.vmax[seg] ** 2 + 2 * p.b_preview * ds))) if i0 < len(ag.vmax) else 5.0
        v0 = max(min(v0, v_cap), 1.0)
        free = p.a_max * (1 - (ag.v / v0) ** p.delta)
        free = max(free, -3.0)
        if math.isinf(gap):
            return free
        dv = ag.v - v_lead
        s_star = p.s0 + max(0.0, ag.v * p.T + ag.v * dv / (2 * math.sqrt(p.a_max * p.b)))
        inter = -p.a_max * (s_star / max(gap, 0.05)) ** 2
        return max(free + inter, p.a_min)

    def _vehicle_step(self, ag: Agent, obstacles, is_ego: bool):
        gap, vl, other = self._leader(ag, obstacles)
        if is_ego:
            # pass static objects with >= 0.9 m lateral clearance (NAVSIM's TTC projects the ego box
            # along its heading while it straddles two lanes; a 0.35 m clearance trips it)
            g_w, v_w, o_w = self._leader(ag, obstacles, half_width=ag.width / 2 + 0.9)
            if o_w is not None and o_w.static and g_w < gap:
                gap, vl, other = g_w, v_w, o_w
        why = "free"
        if other is not None:
            why = {PEDESTRIAN: "pedestrian", BICYCLE: "cyclist", CONE: "static", BARRIER: "static",
                   GENERIC: "static"}.get(other.kind, "vehicle")
            if other.static:
                # keep room to steer around a blockage (the ego: a 16 m lane change; once changing
                # lanes the blockage only limits it while still in the blended path's corridor)
                gap -= (6.0 if ag.s >= ag.lane_change_until else 0.5) if is_ego else 3.0
            if other.kind == VEHICLE and other.static:
                why = "static"
            elif other.kind == VEHICLE and other.done:
                why = "cut_in"
            elif other.kind == VEHICLE and other.brake_phase in (1, 2):
                why = "lead_brake"
        g2, why2 = self._stop_constraints(ag)
        # end of the path (dead end, or the ego in a lane that cannot make the route's turn)
        g3 = ag.path.length - (ag.s + ag.rear_to_center + ag.length / 2) - 1.0
        if is_ego:
            # the ego brakes for the most restrictive constraint, not the nearest one: a car ahead
            # that still makes the yellow must not hide the stop line behind it (following it until
            # the line became the nearest constraint forced a 7 m/s^2 stop)
            a = self._idm_acc(ag, gap, vl)
            for g_c, why_c in ((g2, why2), (g3 if g3 < 80 else math.inf, "lane_end")):
                if math.isinf(g_c):
                    continue
                a_c = self._idm_acc(ag, g_c, 0.0)
                if a_c < a:
                    a, gap, vl, why = a_c, g_c, 0.0, why_c
        else:
            if g2 < gap:
                gap, vl, why = g2, 0.0, why2
            a = self._idm_acc(ag, gap, vl)
        a_free = self._idm_acc(ag, math.inf, 0.0)
        if is_ego:
            # slow down to PASS_SPEED while passing a blockage in (or reaching into) the next lane
            # (move-over / work-zone behaviour): at speed on a bend NAVSIM's straight-ahead TTC
            # projection reaches the cones / the broken-down car in the neighbouring lane
            g_n, _, o_n = self._leader(ag, obstacles, half_width=ag.width / 2 + 2.6, horizon=60.0)
            if o_n is not None and o_n.static:
                v_cap = math.sqrt(PASS_SPEED ** 2 + 2 * 2.0 * max(g_n - 8.0, 0.0))
                a = min(a, self._idm_acc(ag, math.inf, 0.0, v_cap=v_cap))
        if a > a_free - 0.3:
            why = "curve" if a_free < -0.3 else "free"
        if ag.brake_phase in (1, 2):
            a = min(a, -ag.brake_decel if ag.brake_phase == 1 else -2.0)
        if is_ego:
            emergency = a < -3.0 and gap < 2.0 * ag.v + 4.0
            j = 12.0 if emergency else 3.5
            a = float(np.clip(a, ag.a - j * DT, ag.a + j * DT))
            a = float(np.clip(a, -8.0, 2.0))
            if not emergency and a < 0 and ag.v < 3.0:
                a = max(a, -1.2 * ag.v - 0.3)  # ease off the brake when coming to a stop
        ag.limit = why
        ag.a = a
        v_new = max(ag.v + a * DT, 0.0)
        if v_new == 0.0 and ag.v > 0:
            ag.a = -ag.v / DT
        ag.s += 0.5 * (ag.v + v_new) * DT
        ag.v = v_new
        self._update_pose(ag)

    def _lane_change_target_ok(self, ag: Agent, tgt_lane: int, obs, lc_len: float,
                               relaxed: bool = False) -> bool:
        w = self.w
        tp = w.lanes[tgt_lane].path
        s_t = float(tp.project(ag.xy[None])[0][0])
        if s_t + lc_len + 10 > tp.length:
            return False
        d = np.abs(obs["centre"] - ag.xy[None]).max(axis=1)
        sel = [i for i in np.nonzero(d < 140)[0] if obs["agents"][i] is not ag]
        if not sel:
            return True
        P = obs["pts"][sel]
        m = len(sel)
        ss, lt, _ = tp.project(P.reshape(-1, 2), s_t - 40, s_t + 120)
        ss, lt = ss.reshape(m, 8), lt.reshape(m, 8)
        inb = np.abs(lt) < 1.9
        for j in range(m):
            if not inb[j].any():
                continue
            other = obs["agents"][sel[j]]
            lo, hi = float(ss[j][inb[j]].min()), float(ss[j][inb[j]].max())
            if relaxed:
                ahead_need = 4.0 + lc_len * 0.5
                behind_need = 7.0 + 2.0 * other.v
            else:
                ahead_need = max(12.0, 1.2 * ag.v) + lc_len * 0.6
                behind_need = 10.0 + max(0.0, other.v - ag.v) * 3.0 + (0.8 * other.v)
            if hi > s_t - behind_need and lo < s_t + ahead_need:
                return False
        return True

    def _start_lane_change(self, ag: Agent, tgt_lane: int, lc_len: float, elements_after: list):
        w = self.w
        tp = w.lanes[tgt_lane].path
        # prefix: current path from 15 m behind to now
        s_now = ag.s
        back = max(s_now - 15.0, 0.0)
        ps = np.arange(back, s_now, 0.5)
        prefix = ag.path.interp(ps)[0] if len(ps) else np.zeros((0, 2))
        us = np.arange(0.0, lc_len + 1e-9, 0.5)
        cur = ag.path.interp(s_now + us)[0]
        s_t0 = float(tp.project(ag.xy[None])[0][0])
        tgt = tp.interp(s_t0 + us)[0]
        wgt = smoothstep5(us / lc_len)[:, None]
        blend = (1 - wgt) * cur + wgt * tgt
        s_end_t = s_t0 + lc_len
        rest = tp.xy[tp.s > s_end_t + 0.25]
        pre = np.concatenate([prefix, blend, rest])
        path, starts, lim = self._build_path(elements_after, pre)
        speed = w.lanes[tgt_lane].speed_limit
        lim[: len(pre)] = speed
        ag.path = path
        ag.elements = [(tgt_lane, float(s_now - back))] + starts
        ag.vmax = self._vmax(path, lim, ag.idm)
        ag.s = float(s_now - back)
        ag.lane_change_until = ag.s + lc_len
        self._update_pose(ag)

    def _ego_lane_logic(self, obstacles):
        ego, w = self.ego, self.w
        if ego.s < ego.lane_change_until:
            return
        e = ego.element_at()
        if e not in w.lanes:
            return
        lane = w.lanes[e]
        grp = w.groups[lane.group]
        if len(grp.lanes) < 2:
            return
        rem = lane.path.length - float(lane.path.project(ego.xy[None])[0][0])
        # >= 16 m: a shorter 3.7 m change points the ego > 25 deg off its lane (NAVSIM's LQR tracker
        # then swings its box into the neighbouring / oncoming lane, TTC and NC fail)
        lc_len = float(np.clip(2.6 * ego.v, 16.0, 40.0))
        need = self.required_lane_index(lane.group, lane.index)
        tgt_idx = None
        why = None
        if need != lane.index and rem > lc_len + 5:
            tgt_idx, why = need, "route"
        # look far enough ahead to start a pass at speed (it needs lc_len + v + 3 m, up to ~60 m)
        gap, vl, other = self._leader(ego, obstacles, horizon=90.0)
        blocked = other is not None and gap < 90 and (
            other.static or other.kind == BICYCLE or (other.kind == VEHICLE and other.v < 0.5
                                                      and other.brake_phase == 0 and other.limit == "static"))
        if blocked and tgt_idx is None:
            cand = [i for i in (lane.index - 1, lane.index + 1) if 0 <= i < len(grp.lanes)]
            # moving: finish the lane change 1 s before reaching the blockage (NAVSIM's TTC is
            # checked while the ego straddles two lanes); nearly stopped: squeeze out behind it
            room = (gap > lc_len + ego.v * 1.0 + 3.0) if ego.v > 2.0 else (gap > 0.6 * lc_len - 3.0)
            if cand and rem > lc_len + 30 and room:
                tgt_idx, why = cand[0], "pass"
        if tgt_idx is None:
            return
        if why == "route" and other is not None and other.static and gap < 25:
            return
        tgt_lane = grp.lanes[tgt_idx]
        if why == "route":
            # a driver does not move into a lane that is blocked ahead (cones, a broken-down car):
            # stay, pass the blockage, and change for the route after it (or re-route)
            tp = w.lanes[tgt_lane].path
            s_t = float(tp.project(ego.xy[None])[0][0])
            g_t, _, o_t = self._leader(ego, obstacles, path=tp, s=s_t, horizon=90.0)
            if o_t is not None and o_t.static and g_t < 90.0:
                return
        relaxed = ego.v < 1.5 and (rem < 40 or why == "pass")
        if not self._lane_change_target_ok(ego, tgt_lane, obstacles, lc_len, relaxed=relaxed):
            return
        after = self._route_elements_from(tgt_lane)[1:]
        self._start_lane_change(ego, tgt_lane, lc_len, after)
        self.ego_lc_reason = why

    def _agent_lane_logic(self, ag: Agent, obstacles):
        w = self.w
        if ag.s < ag.lane_change_until or ag.done:
            return
        e = ag.element_at()
        if e not in w.lanes:
            return
        lane = w.lanes[e]
        grp = w.groups[lane.group]
        rem = lane.path.length - float(lane.path.project(ag.xy[None])[0][0])
        if ag.cut_in_at >= 0 and self.t >= ag.cut_in_at:
            ego_e = self.ego.element_at()
            lc_len = float(np.clip(2.2 * ag.v, 18.0, 30.0))
            if ego_e in grp.lanes and ego_e != e and rem > lc_len + 8.0:
                ego_front_s = float(w.lanes[ego_e].path.project(self.ego.box()[None, :2])[0][0]) + EGO_LENGTH / 2
                my_rear = float(w.lanes[ego_e].path.project(ag.box()[None, :2])[0][0]) - ag.length / 2
                # only where the expert can brake comfortably: 0.7 x its IDM desired gap, so that the
                # IDM's interaction term stays near 2 a_max (about -3 m/s^2)
                ev, p = self.ego.v, self.ego.idm
                s_star = p.s0 + ev * p.T + ev * max(ev - ag.v, 0.0) / (2 * math.sqrt(p.a_max * p.b))
                if my_rear - ego_front_s > max(7.0, 0.7 * s_star):
                    after = self._route_elements_from(ego_e)
                    self._start_lane_change(ag, ego_e, lc_len, after[1:])
                    self.step_tags.add("cut_in")
                    ag.done = True
                    ag.cut_in_at = -1
            return
        gap, vl, other = self._leader(ag, obstacles, horizon=40.0)
        if other is not None and (other.static or other.kind == BICYCLE) and gap < 30 and len(grp.lanes) > 1:
            cand = [i for i in (lane.index - 1, lane.index + 1) if 0 <= i < len(grp.lanes)]
            lc_len = float(np.clip(2.6 * ag.v, 20.0, 35.0))
            if cand and rem > lc_len + 20:
                tgt = grp.lanes[cand[0]]
                if self._lane_change_target_ok(ag, tgt, obstacles, lc_len):
                    after = [tgt]
                    self._extend_random(after, 3)
                    self._start_lane_change(ag, tgt, lc_len, after[1:])

    def _pedestrian_step(self, ag: Agent):
        if ag.wp_index >= len(ag.waypoints):
            ag.despawn = True
            return
        if not ag.crossing and ag.wp_index == 1:
            if self.t < ag.wait_until or not self._crossing_safe(ag):
                ag.v = 0.0
                return
            ag.crossing = True
        tgt = ag.waypoints[ag.wp_index]
        d = tgt - ag.xy
        dist = float(np.linalg.norm(d))
        speed = ag.idm.speed_factor
        if dist < speed * DT:
            ag.xy = tgt.copy()
            ag.wp_index += 1
            if ag.wp_index == 2:
                ag.crossing = False
        else:
            ag.heading = math.atan2(d[1], d[0])
            ag.xy = ag.xy + d / dist * speed * DT
        ag.v = speed

    def _crossing_safe(self, ped: Agent) -> bool:
        cw = self.w.crosswalks[ped.crosswalk]
        c = cw.polygon.mean(axis=0)
        for ag in self.agents + [self.ego]:
            if ag.path is None or ag.despawn or ag is ped or ag.kind not in (VEHICLE, BICYCLE):
                continue
            if np.linalg.norm(ag.xy - c) > 90:
                continue
            ss, lat, _ = ag.path.project(c[None], ag.s - 15, ag.s + 90)
            if abs(lat[0]) > 7.5:
                continue
            front = ag.rear_to_center + ag.length / 2
            d = float(ss[0]) - CROSSWALK_D / 2 - (ag.s + front)
            if -(CROSSWALK_D + ag.length + 1.0) < d < 0:
                return False  # on the crosswalk
            if d >= 0 and d < ag.v ** 2 / (2 * 1.8) + (2.0 + ag.v * 1.0 if ag.v > 0.5 else -1.0):
                return False
        return True

    # ------------------------------------------------------------------ main loop
    def _extend_paths(self):
        for ag in self.agents:
            if ag.path is None or ag.static:
                continue
            if ag.path.length - ag.s < 80 and ag.s >= ag.lane_change_until:
                last = ag.elements[-1][0]
                if not self.w.successors(last):
                    if ag.path.length - ag.s < 2:
                        ag.despawn = True
                    continue
                # rebuild from the current element onwards
                e = ag.element_at()
                idx = [x for x, _ in ag.elements].index(e)
                elems = [x for x, _ in ag.elements[idx:]]
                self._extend_random(elems, 2)
                s_on = ag.s - ag.elements[idx][1]
                if idx == 0 and ag.lane_change_until >= 0:
                    continue  # keep the lane-change geometry until it is behind
                xy_before = ag.xy.copy()
                self._set_path(ag, elems, s_on)
                if np.linalg.norm(ag.xy - xy_before) > 0.05:
                    # the element's own geometry differs (an old lane-change prefix): project
                    s2 = float(ag.path.project(xy_before[None])[0][0])
                    ag.s = s2
                    self._update_pose(ag)

    def _respawn(self):
        ego = self.ego
        alive = [a for a in self.agents if not a.despawn and (a.xy is None or np.linalg.norm(a.xy - ego.xy) < 150)]
        self.agents = alive
        n_moving = sum(1 for a in alive if a.path is not None and not a.static)
        if n_moving < 22 and self.rng.uniform() < 0.3:
            w = self.w
            lanes = list(w.lanes.values())
            lane = lanes[int(self.rng.integers(len(lanes)))]
            xy0 = lane.path.xy[0]
            d = np.linalg.norm(xy0 - ego.xy)
            if 80 < d < 130:
                self._spawn_vehicle_on(lane.id, 1.0, 0.8 * lane.speed_limit)
        if self.t >= self.ped_spawn_next:
            self.ped_spawn_next = self.t + float(self.rng.uniform(2, 5))
            cands = [cw for cw in self.w.crosswalks if 40 < np.linalg.norm(cw.polygon.mean(0) - ego.xy) < 140]
            if cands and sum(1 for a in self.agents if a.kind == PEDESTRIAN) < 12:
                self._spawn_pedestrian(cands[int(self.rng.integers(len(cands)))], wait=float(self.rng.uniform(0, 5)))

    def _brake_events(self):
        for ag in self.agents:
            if ag.brake_at < 0 or ag.brake_phase == 3:
                continue
            if ag.brake_phase == 0 and self.t >= ag.brake_at:
                ag.brake_phase = 1
                self.step_tags.add("lead_brake")
            if ag.brake_phase == 1 and ag.v <= ag.brake_target + 1e-3:
                ag.brake_phase = 2
                ag.brake_hold_until = self.t + ag.brake_hold
            if ag.brake_phase == 2 and self.t >= ag.brake_hold_until:
                ag.brake_phase = 3

    def step(self):
        self._brake_events()
        obs = self._obstacle_points()
        self._ego_lane_logic(obs)
        self._n_step = getattr(self, "_n_step", 0) + 1
        for i, ag in enumerate(self.agents):
            if ag.path is not None and not ag.static and not ag.despawn and (
                    (i + self._n_step) % 5 == 0 or ag.cut_in_at >= 0):  # a pending cut-in: every step
                self._agent_lane_logic(ag, obs)
        # compute all accelerations from the same snapshot, then integrate
        for ag in self.agents:
            if ag.despawn or ag.static:
                continue
            if ag.kind == PEDESTRIAN:
                self._pedestrian_step(ag)
            elif ag.path is not None:
                self._vehicle_step(ag, obs, is_ego=False)
        self._vehicle_step(self.ego, obs, is_ego=True)
        e = self.ego.element_at()
        if not self.driven or self.driven[-1] != e:
            self.driven.append(e)
        self.step_tags.add(self.ego.limit)
        if self.ego.limit == "lane_end" and self.ego.s >= self.ego.lane_change_until:
            self._reroute()
        self.t += DT
        self._extend_paths()
        self._respawn()

    def _reroute(self):
        """The ego cannot reach the lane its route needs: take a turn its lane allows, re-plan."""
        w, ego = self.w, self.ego
        e = ego.element_at()
        if e not in w.lanes:
            return
        lane = w.lanes[e]
        rem = lane.path.length - float(lane.path.project(ego.xy[None])[0][0])
        if rem > 30:
            return
        opts = [c for c in lane.successors if w.groups[w.lanes[w.connectors[c].entry_lane].group].to_int is not None]
        if not opts:
            return
        opts.sort(key=lambda c: w.connectors[c].turn != TURN_STRAIGHT)
        con = w.connectors[opts[0]]
        idx = next(i for i, (g, _) in enumerate(self.route) if g == lane.group)
        new_tail = self._plan_route(con.entry_lane)
        self.route = self.route[:idx] + [(lane.group, con.group_connector)] + new_tail
        elems = self._route_elements_from(e)
        s_on = float(lane.path.project(ego.xy[None])[0][0])
        xy0 = ego.xy.copy()
        # keep the current geometry up to here: project onto the rebuilt lane path
        self._set_path(ego, elems, s_on)
        if np.linalg.norm(ego.xy - xy0) > 0.3:
            # in a lane-change remainder: fall back to the old position along the new path
            ego.s = float(ego.path.project(xy0[None])[0][0])
            self._update_pose(ego)
        self.rerouted = True

    def final_route(self) -> list:
        """Roadblock ids (lane groups and lane-group connectors) the ego drove, then the rest of its
        planned route."""
        w = self.w
        ids = []
        for e in self.driven:
            rb = w.roadblock_of(e)
            if not ids or ids[-1] != rb:
                ids.append(rb)
        last = ids[-1]
        tail = self.route_roadblocks()
        if last in tail:
            ids += tail[tail.index(last) + 1:]
        return ids

    def snapshot(self) -> dict:
        """The current world state (local frame)."""
        ego = self.ego
        objs = []
        for ag in self.agents:
            if ag.despawn or ag.xy is None:
                continue
            objs.append(dict(kind=ag.kind, track=ag.track, box=ag.box(), height=ag.height,
                             velocity=ag.velocity(), color=ag.color, static=ag.static))
        e = ego.element_at()
        lights = {}
        for con in self.w.connectors.values():
            inter = self.w.intersections[con.intersection]
            if np.linalg.norm(inter.center - ego.xy) < 120:
                lights[con.id] = self.light(con.id)
        curv = float(ego.path.curvature_at(ego.s))
        return dict(t=self.t, ego_xy=ego.xy.copy(), ego_heading=ego.heading, ego_v=ego.v, ego_a=ego.a,
                    ego_curv=curv, ego_box=ego.box(), ego_element=e, ego_limit=ego.limit,
                    ego_lane_change=bool(ego.s < ego.lane_change_until),
                    objects=objs, lights=lights)

    def ego_centerline(self, radius_back=30.0, ahead=120.0) -> np.ndarray:
        """The route centreline near the ego (lane-level, without the lane-change blend)."""
        e = self.ego.element_at()
        lane = e if e in self.w.lanes else self.w.connectors[e].entry_lane
        if e in self.w.connectors:
            elems = [e] + self._route_elements_from(lane)
        else:
            elems = self._route_elements_from(lane)
        pts = np.concatenate([self.w.element_path(x).xy for x in elems])
        return pts

    def check_ego(self) -> Optional[str]:
        """None if the ego box overlaps no other box and all its corners are on drivable area."""
        eb = self.ego.box()
        boxes = [a.box() for a in self.agents if not a.despawn and a.xy is not None]
        if boxes:
            ov = geo.boxes_overlap(eb[None], np.stack(boxes))
            if np.any(ov):
                k = int(np.argmax(ov))
                live = [a for a in self.agents if not a.despawn and a.xy is not None]
                return f"collision with {live[k].kind} at t={self.t:.1f}"
        corners = geo.box_corners(eb)
        poly, mask, cen, rad = self._drv_pad
        near = np.linalg.norm(cen - eb[None, :2], axis=1) < rad + 8.0
        poly, mask = poly[near], mask[near]
        inside = geo.points_in_polygon(np.broadcast_to(corners, (len(poly), 4, 2)), poly, mask)
        if not np.all(inside.any(axis=0)):
            return f"ego off the drivable area at t={self.t:.1f}"
        return None


def _pad_polygons(polys):
    V = max(len(p) for p in polys)
    out = np.zeros((len(polys), V, 2))
    mask = np.zeros((len(polys), V), bool)
    for i, p in enumerate(polys):
        out[i, : len(p)] = p
        mask[i, : len(p)] = True
    cen = np.stack([p.mean(0) for p in polys])
    rad = np.array([np.linalg.norm(p - p.mean(0), axis=1).max() for p in polys])
    return out, mask, cen, rad


def simulate(world: WorldMap, seed_seq, scenario: str, num_frames: int, warmup_s: float = 3.0,
             max_tries: int = 6):
    """Run an episode; returns (episode, list of per-frame snapshots + centrelines, tries, rejects).

    Each try uses a child of `seed_seq`; a try is rejected when `Episode.check_ego` fails at any
    10 Hz step or the ego gets stuck at a lane end."""
    rejects = []
    children = seed_seq.spawn(max_tries)
    for k in range(max_tries):
        rng = np.random.default_rng(children[k])
        ep = Episode(world, rng, scenario, warmup_s=warmup_s)
        ep.ego_lc_reason = None
        n_steps = int(round(warmup_s / DT)) + num_frames * STEPS_PER_FRAME
        first = int(round(warmup_s / DT))
        frames, err, stuck = [], None, 0
        for i in range(n_steps):
            if i >= first and (i - first) % STEPS_PER_FRAME == 0:
                if frames:
                    frames[-1]["tags"] = sorted(ep.step_tags)
                snap = ep.snapshot()
                snap["lc_reason"] = ep.ego_lc_reason if snap["ego_lane_change"] else None
                frames.append(snap)
                ep.step_tags = set()
            ep.step()
            err = ep.check_ego()
            if err is None and ep.ego.limit == "lane_end" and ep.ego.v < 0.05:
                stuck += 1
                if stuck > 30:
                    err = "ego stuck at a lane end"
            else:
                stuck = 0
            if err is not None:
                break
        if frames:
            frames[-1]["tags"] = sorted(ep.step_tags)
        if err is None:
            return ep, frames, k + 1, rejects
        rejects.append(err)
    raise RuntimeError(f"scenario {scenario}: no valid episode in {max_tries} tries: {rejects}")
